"""The CPM with one encoder per image stream (touchline's per-stream layout) in PyTorch, for
bench/cpm_torch.py's `--preset paper` and `--preset mixed`.

The fusion transformer, force encoder and action encoder are train/fixtures/cpm_reference.py's
modules (imported, unchanged); only the image side differs from the reference's one shared
small CNN. Each stream has its own encoder:

  * `embeddings`: precomputed frozen-encoder vectors (DINOv2-S/14: width 384), `tokens` per
    image (1: the pooled CLS; 1 + g * g with a patch grid g), one Linear(width, d) per stream
    applied to each token;
  * `small_cnn`: the reference's small CNN (three 3 x 3 stride-2 convolutions with ReLU, global
    average pooling, Linear(c3, d));
  * `resnet18`: torchvision's `resnet18()` trunk (random init, no `fc`, BatchNorm in train mode
    while training), global-average pooled 512 -> Linear(512, d).

Pixels are normalised with ImageNet's mean and std (as the reference does for its CNN).
Observation tokens: CLS, then for each image stream in order, for each observation step, that
stream's tokens; then the force-field tokens (step, then sensor). Learned positions
`[1, 1 + T, d]` over all of them.

Call `ref.configure(...)` with the sizes before building: the reference's modules read D,
HEADS, CNN, A, ACT, H, E from there.
"""

import math
import sys
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "train" / "fixtures"))
import cpm_reference as ref  # noqa: E402

KINDS = ("embeddings", "small_cnn", "resnet18")


class Stream:
    """One image stream: its encoder `kind`, and for `embeddings` the token count and width."""

    def __init__(self, kind, tokens=1, width=384):
        if kind not in KINDS:
            raise ValueError(f"stream kind {kind!r}: one of {', '.join(KINDS)}")
        self.kind = kind
        self.tokens = tokens if kind == "embeddings" else 1
        self.width = width

    def __repr__(self):
        if self.kind == "embeddings":
            return f"embeddings({self.tokens}x{self.width})"
        return self.kind


class EmbeddingEncoder(nn.Module):
    def __init__(self, width):
        super().__init__()
        self.proj = nn.Linear(width, ref.D)

    def forward(self, x):  # [B, N_OBS, tokens, width] -> [B, N_OBS * tokens, D]
        b = x.shape[0]
        return self.proj(x).reshape(b, -1, ref.D)


class PixelEncoder(nn.Module):
    """uint8 [B, N_OBS, S, S, 3] -> [B, N_OBS, D] through `trunk` (normalised pixels in)."""

    def __init__(self, trunk):
        super().__init__()
        self.trunk = trunk

    def forward(self, images):
        b, n, s = images.shape[0], images.shape[1], images.shape[2]
        x = images.to(torch.get_default_dtype()).permute(0, 1, 4, 2, 3) / 255.0
        x = x.reshape(b * n, 3, s, s)
        x = (x - ref.MEAN.to(x.dtype)) / ref.STD.to(x.dtype)
        return self.trunk(x).view(b, n, ref.D)


class ResNet18(nn.Module):
    def __init__(self):
        super().__init__()
        import torchvision

        self.trunk = torchvision.models.resnet18()  # random init
        self.trunk.fc = nn.Identity()  # the global-average-pooled 512
        self.proj = nn.Linear(512, ref.D)

    def forward(self, x):
        return self.proj(self.trunk(x))


def encoder(stream):
    if stream.kind == "embeddings":
        return EmbeddingEncoder(stream.width)
    if stream.kind == "small_cnn":
        return PixelEncoder(ref.Image())
    return PixelEncoder(ResNet18())


class StreamCpm(nn.Module):
    def __init__(self, streams):
        super().__init__()
        self.streams = list(streams)
        self.encoders = nn.ModuleList([encoder(s) for s in self.streams])
        self.force = ref.Force()
        tokens = 1 + sum(s.tokens for s in self.streams) * ref.N_OBS + ref.SENSORS * ref.N_OBS
        self.cls = nn.Parameter(torch.randn(1, 1, ref.D) * 0.02)
        self.pos = nn.Parameter(torch.randn(1, tokens, ref.D) * 0.02)
        self.blocks = nn.ModuleList([ref.Block() for _ in range(ref.LAYERS)])
        self.norm = nn.LayerNorm(ref.D, eps=1e-5)
        self.obs_proj = nn.Linear(ref.D, ref.E)
        self.action = ref.Action()
        self.logit_scale = nn.Parameter(torch.tensor([math.log(1 / 0.07)]))

    def observe(self, inputs, force):
        # inputs: one per stream (embeddings [B, N_OBS, tokens, width] or uint8 pixels
        # [B, N_OBS, S, S, 3]); force: [B, N_OBS, SENSORS, 35, 20, 3]
        b = force.shape[0]
        parts = [self.cls.expand(b, 1, ref.D)]
        parts += [enc(x) for enc, x in zip(self.encoders, inputs)]
        parts.append(self.force(force.reshape(b, ref.N_OBS * ref.SENSORS, -1)))
        x = torch.cat(parts, dim=1) + self.pos
        for block in self.blocks:
            x = block(x)
        return F.normalize(self.obs_proj(self.norm(x)[:, 0]), dim=-1)

    def act(self, actions):
        return F.normalize(self.action(actions), dim=-1)

    def random_inputs(self, batch, side):
        """Inputs of the streams' shapes, drawn once (the bench times the model alone)."""
        out = []
        for s in self.streams:
            if s.kind == "embeddings":
                out.append(torch.randn(batch, ref.N_OBS, s.tokens, s.width))
            else:
                out.append(torch.randint(0, 256, (batch, ref.N_OBS, side, side, 3), dtype=torch.uint8))
        return out


def parameter_breakdown(model):
    """Trainable parameters by top-level part (per stream encoder separately)."""
    parts = {}
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        head = name.split(".")[0]
        if head in ("encoders", "blocks"):
            head = ".".join(name.split(".")[:2]) if head == "encoders" else "blocks"
        parts[head] = parts.get(head, 0) + p.numel()
    return parts
