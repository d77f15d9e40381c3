"""The CPM of touchline's `cpu_small` preset in PyTorch, trained on random inputs of the same
shapes: samples/s on the same cores, beside `cargo bench --workspace --bench cpm`.

Same modules as train/fixtures/cpm_reference.py (imported from there), f32, AdamW, the
symmetric InfoNCE loss, gradient clipping at 1.0; inputs drawn once (the model alone, as the
Rust figure "training step alone").

    python bench/cpm_torch.py [--threads 2] [--steps 30]
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "train" / "fixtures"))
import cpm_reference as ref  # noqa: E402

parser = argparse.ArgumentParser()
parser.add_argument("--threads", type=int, default=2)
parser.add_argument("--steps", type=int, default=30)
args = parser.parse_args()
torch.set_num_threads(args.threads)
torch.manual_seed(0)

# TrainConfig::cpu_small on the simulator's TacUMI data: 3 image streams x 1 step at 32 px,
# 2 force sensors, chunks of 16 x 10, batch 32.
ref.configure(B=32, STREAMS=3, N_OBS=1, SIDE=32, SENSORS=2, H=16, A=10, D=64, HEADS=4, LAYERS=2, E=32,
              CNN=(8, 16, 32), ACT=32)
model = ref.Cpm()
print(f"PyTorch {torch.__version__}, {args.threads} threads; {sum(p.numel() for p in model.parameters())} parameters")
optim = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-4)
images = torch.randint(0, 256, (ref.B, ref.STREAMS, ref.N_OBS, ref.SIDE, ref.SIDE, 3), dtype=torch.uint8)
force = torch.randn(ref.B, ref.N_OBS, ref.SENSORS, 35, 20, 3)
actions = torch.randn(ref.B, ref.H, ref.A)
mask = torch.zeros(ref.B, ref.B, dtype=torch.bool)
times = []
for step in range(args.steps + 3):
    t = time.perf_counter()
    loss = ref.info_nce(model.observe(images, force), model.act(actions), model.logit_scale, mask)
    optim.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    optim.step()
    if step >= 3:
        times.append(time.perf_counter() - t)
median = statistics.median(times)
print(f"training step (PyTorch): median {1e3 * median:.1f} ms, {ref.B / median:.0f} samples/s")
