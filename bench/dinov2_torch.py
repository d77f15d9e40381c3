"""PyTorch twin of `touchline embed`'s encoder cost: images/s of a transformers Dinov2Model
(ViT-S/14, the size of facebook/dinov2-small; random weights cost the same) at 224 x 224 on
this machine's cores, batch 32, eval and no_grad, beside the burn figure `touchline embed`
prints.

    python bench/dinov2_torch.py --model /path/to/dinov2-folder [--threads 2] [--batch 32]
"""
import argparse
import time

import torch
from transformers import Dinov2Model

p = argparse.ArgumentParser()
p.add_argument("--model", required=True)
p.add_argument("--threads", type=int, default=2)
p.add_argument("--batch", type=int, default=32)
p.add_argument("--side", type=int, default=224)
p.add_argument("--runs", type=int, default=3)
a = p.parse_args()
torch.set_num_threads(a.threads)
model = Dinov2Model.from_pretrained(a.model).eval()
x = torch.randn(a.batch, 3, a.side, a.side)
with torch.no_grad():
    model(pixel_values=x)  # warm-up
    for run in range(a.runs):
        t = time.perf_counter()
        model(pixel_values=x)
        dt = time.perf_counter() - t
        print(f"run {run}: {a.batch} images at {a.side} in {dt:.2f} s: {a.batch / dt:.1f} images/s "
              f"(torch {torch.__version__}, {a.threads} threads)")
