"""The CPM of touchline's `cpu_small` preset in PyTorch, trained on random inputs of the same
shapes: samples/s on the same cores, beside `cargo bench --workspace --bench cpm`.

Same modules as train/fixtures/cpm_reference.py (imported from there), f32, AdamW, the
symmetric InfoNCE loss, gradient clipping at 1.0; inputs drawn once (the model alone, as the
Rust figure "training step alone").

    python bench/cpm_torch.py [--threads 2] [--steps 30]

With `--preset paper` or `--preset mixed`, the per-stream layout (one encoder per image
stream, bench/cpm_torch_streams.py):

  * paper: the paper's model over frozen DINOv2-S/14 embeddings: 3 image streams of width 384
    (1 pooled token each, or 1 + g * g with `--patch-grid g`), 2 observation steps, 2 force
    sensors, chunks of 16 x 10, d_model 768, 12 heads, 16 blocks, MLP ratio 4, O/a width 512,
    256 action channels, batch 64, AdamW lr 1e-5;
  * mixed: cpu_small's widths (d 64, 4 heads, 2 blocks, width 32, 32 action channels, CNN
    (8, 16, 32), batch 32, 32 px, 1 observation step), the wrist camera as 384-wide
    embeddings, the two tactile streams through ResNet18 trunks trained with the model.

    python bench/cpm_torch.py --preset paper [--patch-grid 4] [--threads 2] [--steps N] [--warmup K]
    python bench/cpm_torch.py --preset mixed [--streams embeddings,resnet18,small_cnn]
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
parser.add_argument("--warmup", type=int, default=3, help="untimed steps before the timed ones")
parser.add_argument("--preset", choices=["cpu_small", "paper", "mixed"], default="cpu_small",
                    help="cpu_small: the reference's shared small CNN over pixels; paper, mixed: "
                         "one encoder per image stream")
parser.add_argument("--patch-grid", type=int, default=0,
                    help="embedding streams carry 1 + g*g tokens (CLS and a g x g patch grid) "
                         "instead of the pooled one (paper, mixed)")
parser.add_argument("--streams", default=None,
                    help="comma-separated encoder per image stream, of embeddings, small_cnn, "
                         "resnet18 (paper, mixed; default: the preset's)")
parser.add_argument("--breakdown", action="store_true",
                    help="also print the trainable parameters by part (paper, mixed)")
args = parser.parse_args()
torch.set_num_threads(args.threads)
torch.manual_seed(0)

if args.preset == "cpu_small":
    # TrainConfig::cpu_small on the simulator's TacUMI data: 3 image streams x 1 step at 32 px,
    # 2 force sensors, chunks of 16 x 10, batch 32.
    ref.configure(B=32, STREAMS=3, N_OBS=1, SIDE=32, SENSORS=2, H=16, A=10, D=64, HEADS=4, LAYERS=2,
                  E=32, CNN=(8, 16, 32), ACT=32)
    model = ref.Cpm()
    print(f"PyTorch {torch.__version__}, {args.threads} threads; {sum(p.numel() for p in model.parameters())} parameters")
    optim = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-4)
    images = torch.randint(0, 256, (ref.B, ref.STREAMS, ref.N_OBS, ref.SIDE, ref.SIDE, 3), dtype=torch.uint8)
    force = torch.randn(ref.B, ref.N_OBS, ref.SENSORS, 35, 20, 3)
    observe = lambda: model.observe(images, force)  # noqa: E731
    label, rate = "PyTorch", "{:.0f}"
else:
    import cpm_torch_streams as streams_mod

    if args.preset == "paper":
        ref.configure(B=64, N_OBS=2, SIDE=224, SENSORS=2, H=16, A=10, D=768, HEADS=12, LAYERS=16,
                      E=512, CNN=(8, 16, 32), ACT=256)
        kinds, lr = ["embeddings"] * 3, 1e-5
    else:
        ref.configure(B=32, N_OBS=1, SIDE=32, SENSORS=2, H=16, A=10, D=64, HEADS=4, LAYERS=2,
                      E=32, CNN=(8, 16, 32), ACT=32)
        kinds, lr = ["embeddings", "resnet18", "resnet18"], 1e-3
    if args.streams:
        kinds = args.streams.split(",")
    tokens = 1 + args.patch_grid ** 2 if args.patch_grid else 1
    streams = [streams_mod.Stream(k, tokens=tokens, width=384) for k in kinds]
    ref.configure(STREAMS=len(streams))
    model = streams_mod.StreamCpm(streams)
    model.train()  # BatchNorm (ResNet18 streams) in train mode
    trainable = [p for p in model.parameters() if p.requires_grad]
    n_tokens = model.pos.shape[1]
    print(f"PyTorch {torch.__version__}, {args.threads} threads; preset {args.preset}, streams "
          f"{', '.join(map(repr, streams))}, n_obs {ref.N_OBS}, {n_tokens} tokens, batch {ref.B}; "
          f"{sum(p.numel() for p in trainable)} trainable parameters")
    if args.breakdown:
        parts = streams_mod.parameter_breakdown(model)
        print("  " + ", ".join(f"{k} {v}" for k, v in parts.items()))
    optim = torch.optim.AdamW(trainable, lr=lr, weight_decay=1e-4)
    inputs = model.random_inputs(ref.B, ref.SIDE)
    force = torch.randn(ref.B, ref.N_OBS, ref.SENSORS, 35, 20, 3)
    observe = lambda: model.observe(inputs, force)  # noqa: E731
    label, rate = f"PyTorch, {args.preset}", "{:.1f}"
actions = torch.randn(ref.B, ref.H, ref.A)
mask = torch.zeros(ref.B, ref.B, dtype=torch.bool)
times = []
for step in range(args.steps + args.warmup):
    t = time.perf_counter()
    loss = ref.info_nce(observe(), model.act(actions), model.logit_scale, mask)
    optim.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    optim.step()
    if step >= args.warmup:
        times.append(time.perf_counter() - t)
median = statistics.median(times)
print(f"training step ({label}): median {1e3 * median:.1f} ms, {rate.format(ref.B / median)} samples/s")
