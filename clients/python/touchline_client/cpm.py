"""A touchline CPM (Contact Physical Model) in PyTorch, from ``touchline export cpm``.

``Cpm.from_export(folder)`` builds the model the folder's ``cpm.json`` describes and loads
``model.safetensors`` into it: the same modules, parameter names and arithmetic as
touchline's burn model (``touchline_train::Cpm``), so that its scores and its gradient with
respect to the action chunk are burn's (tests/cpm_torch.rs runs both on the same inputs).

    cpm = Cpm.from_export("cpm-export").eval()
    o = cpm.observe(streams=[wrist_pixels, tactile_embeddings], force=force_fields)
    s = cpm.score_chunks(o, actions)          # O_t . a_t, one per chunk
    grad = torch.autograd.grad(s.sum(), actions)[0]

Inputs are what touchline's batches hold, already normalised:

- ``streams``: one tensor per image stream of ``config["streams"]``, in that order: pixels
  ``[batch * n_obs, 3, side, side]`` (ImageNet-normalised RGB; sample, then step) for a stream
  whose ``input.kind`` is ``pixels``, or embeddings ``[batch, n_obs * tokens, width]`` (step,
  then token) for ``embeddings``. Checkpoints of earlier builds (``streams`` empty) read
  ``images`` ``[batch * streams * n_obs, 3, side, side]`` or ``embeddings``
  ``[batch, streams * n_obs, width]`` instead.
- ``force``: ``[batch, n_obs * sensors, 2100]`` (step-major), where the model reads force.
- ``actions``: ``[batch, horizon, action_dim]`` in the CPM's normalised action space
  (``normalizer`` of ``cpm.json``: ``a_n = scale * a + offset``).

Needs torch and safetensors (``pip install touchline-client[cpm]``).
"""

from __future__ import annotations

import json
import math
import pathlib
from typing import Any, Dict, List, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["Cpm", "CpmExportError", "FORCE_FIELD_VALUES", "info_nce"]

#: Values of one force field: 35 x 20 taxels, 3-D force each.
FORCE_FIELD_VALUES = 35 * 20 * 3
#: burn's L2 normalisation floor.
L2_EPS = 1e-12
#: The layout of ``cpm.json`` this module reads.
EXPORT_VERSION = 1


class CpmExportError(ValueError):
    """An export folder this module cannot read, with the file and what was expected."""


def l2_normalize(x: torch.Tensor) -> torch.Tensor:
    return x / x.pow(2).sum(dim=1, keepdim=True).sqrt().clamp_min(L2_EPS)


def info_nce(
    o: torch.Tensor, a: torch.Tensor, logit_scale: torch.Tensor, mask: Optional[torch.Tensor] = None
) -> "tuple[torch.Tensor, torch.Tensor]":
    """touchline's training loss (``touchline_train::info_nce``): symmetric InfoNCE over a
    batch, ``logits = exp(logit_scale) O a^T``, entries where ``mask`` is true (same episode,
    nearer than the spec's ``min_dt``: not a true negative) left out of both softmaxes, the
    diagonal never. Returns the loss and the cosine similarities."""
    b = o.shape[0]
    similarity = o @ a.T
    logits = similarity * logit_scale.exp().reshape(1, 1)
    if mask is not None:
        eye = torch.eye(b, dtype=torch.bool, device=o.device)
        logits = logits.masked_fill(mask.bool() & ~eye, -1e9)
    forward = torch.log_softmax(logits, dim=1).diagonal()
    backward = torch.log_softmax(logits.T, dim=1).diagonal()
    return (-forward.mean() - backward.mean()) / 2, similarity


class SmallCnn(nn.Module):
    """Three 3 x 3 stride-2 convolutions with ReLU, global average pooling, a projection."""

    def __init__(self, channels: Sequence[int], d_model: int):
        super().__init__()
        c1, c2, c3 = channels
        self.conv1 = nn.Conv2d(3, c1, 3, stride=2, padding=1)
        self.conv2 = nn.Conv2d(c1, c2, 3, stride=2, padding=1)
        self.conv3 = nn.Conv2d(c2, c3, 3, stride=2, padding=1)
        self.proj = nn.Linear(c3, d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.conv1(x))
        x = F.relu(self.conv2(x))
        x = F.relu(self.conv3(x))
        return self.proj(x.mean(dim=(2, 3)))


class Downsample(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 1, stride=stride, bias=False)
        self.bn = nn.BatchNorm2d(cout, eps=1e-5)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.bn(self.conv(x))


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout, eps=1e-5)
        self.conv2 = nn.Conv2d(cout, cout, 3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout, eps=1e-5)
        self.downsample = Downsample(cin, cout, stride) if stride != 1 or cin != cout else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + identity)


class ResNet18(nn.Module):
    """torchvision's ResNet18 trunk (burn's names: ``downsample.conv``/``downsample.bn``),
    the pooled ``layer4`` output; ``base`` channels in the stem (torchvision: 64)."""

    def __init__(self, base: int = 64):
        super().__init__()
        self.conv1 = nn.Conv2d(3, base, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(base, eps=1e-5)

        def stage(cin: int, cout: int, stride: int) -> nn.ModuleList:
            return nn.ModuleList([BasicBlock(cin, cout, stride), BasicBlock(cout, cout, 1)])

        self.layer1 = stage(base, base, 1)
        self.layer2 = stage(base, 2 * base, 2)
        self.layer3 = stage(2 * base, 4 * base, 2)
        self.layer4 = stage(4 * base, 8 * base, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.bn1(self.conv1(x)))
        x = F.max_pool2d(x, 3, stride=2, padding=1)
        for block in [*self.layer1, *self.layer2, *self.layer3, *self.layer4]:
            x = block(x)
        return x.flatten(2).mean(dim=2)


class StreamEncoder(nn.Module):
    """One image stream's encoder: a small CNN, a co-trained ResNet18 and its projection, or
    the projection of a frozen encoder's embeddings."""

    def __init__(self, cnn: Optional[SmallCnn], resnet: Optional[ResNet18], projection: Optional[nn.Linear]):
        super().__init__()
        self.cnn = cnn
        self.resnet = resnet
        self.projection = projection

    def forward(self, data: torch.Tensor, batch: int) -> torch.Tensor:
        if self.cnn is not None:
            tokens = self.cnn(data)
        elif self.resnet is not None:
            tokens = self.projection(self.resnet(data))
        else:
            return self.projection(data)
        return tokens.reshape(batch, tokens.shape[0] // max(batch, 1), tokens.shape[1])


class ForceEncoder(nn.Module):
    def __init__(self, d_model: int):
        super().__init__()
        self.fc1 = nn.Linear(FORCE_FIELD_VALUES, d_model)
        self.fc2 = nn.Linear(d_model, d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class Attention(nn.Module):
    def __init__(self, d_model: int, heads: int):
        super().__init__()
        self.heads = heads
        self.query = nn.Linear(d_model, d_model)
        self.key = nn.Linear(d_model, d_model)
        self.value = nn.Linear(d_model, d_model)
        self.proj = nn.Linear(d_model, d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, d = x.shape
        dh = d // self.heads

        def split(y: torch.Tensor) -> torch.Tensor:
            return y.reshape(b, t, self.heads, dh).transpose(1, 2)

        q, k, v = split(self.query(x)), split(self.key(x)), split(self.value(x))
        weights = torch.softmax(q @ k.transpose(2, 3) / math.sqrt(dh), dim=3)
        return self.proj((weights @ v).transpose(1, 2).reshape(b, t, d))


class Mlp(nn.Module):
    def __init__(self, d_model: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(d_model, hidden)
        self.fc2 = nn.Linear(hidden, d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class Block(nn.Module):
    """A pre-norm transformer block (burn's ``nn::Block`` without layer scale)."""

    def __init__(self, d_model: int, heads: int, hidden: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(d_model, eps=1e-5)
        self.attn = Attention(d_model, heads)
        self.norm2 = nn.LayerNorm(d_model, eps=1e-5)
        self.mlp = Mlp(d_model, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class ActionEncoder(nn.Module):
    """Two 1-D convolutions over the chunk's steps (kernel 3, same padding), then an MLP."""

    def __init__(self, action_dim: int, channels: int, horizon: int, d_model: int, embed_dim: int):
        super().__init__()
        self.conv1 = nn.Conv1d(action_dim, channels, 3, padding=1)
        self.conv2 = nn.Conv1d(channels, channels, 3, padding=1)
        self.fc1 = nn.Linear(channels * horizon, d_model)
        self.fc2 = nn.Linear(d_model, embed_dim)

    def forward(self, actions: torch.Tensor) -> torch.Tensor:
        x = F.gelu(self.conv1(actions.transpose(1, 2)))
        x = F.gelu(self.conv2(x))
        return self.fc2(F.gelu(self.fc1(x.flatten(1))))


def _tokens_per_step(config: Dict[str, Any]) -> int:
    streams = config.get("streams") or []
    if not streams:
        return int(config["image_streams"])
    return sum(int(s["input"].get("tokens", 1)) if s["input"]["kind"] == "embeddings" else 1 for s in streams)


class Cpm(nn.Module):
    """The CPM of a ``cpm.json``'s ``cpm`` configuration (``touchline_train::CpmConfig``)."""

    def __init__(self, config: Dict[str, Any]):
        super().__init__()
        self.config = dict(config)
        d = int(config["d_model"])
        n_obs = int(config["n_obs"])
        channels = config["cnn_channels"]
        streams = config.get("streams") or []
        legacy = not streams
        image_streams = int(config["image_streams"])
        width = int(config.get("embedding_width", 0))
        self.image = SmallCnn(channels, d) if legacy and image_streams > 0 and width == 0 else None
        self.embedding = nn.Linear(width, d) if legacy and image_streams > 0 and width > 0 else None
        encoders: List[StreamEncoder] = []
        for stream in streams:
            entry = stream["input"]
            if entry["kind"] == "pixels" and entry["encoder"] == "small_cnn":
                encoders.append(StreamEncoder(SmallCnn(channels, d), None, None))
            elif entry["kind"] == "pixels" and entry["encoder"] == "resnet18":
                base = int(config.get("resnet18_width", 64))
                encoders.append(StreamEncoder(None, ResNet18(base), nn.Linear(8 * base, d)))
            elif entry["kind"] == "embeddings":
                encoders.append(StreamEncoder(None, None, nn.Linear(int(entry["width"]), d)))
            else:
                raise CpmExportError(f"cpm.json: stream {stream.get('name')!r}: unknown input {entry}")
        self.encoders = nn.ModuleList(encoders)
        use_force = bool(config.get("use_force", True))
        force_tokens = int(config["force_sensors"]) * n_obs if use_force else 0
        self.force = ForceEncoder(d) if force_tokens > 0 else None
        tokens = _tokens_per_step(config) * n_obs + force_tokens
        self.cls = nn.Parameter(torch.zeros(1, 1, d))
        self.pos = nn.Parameter(torch.zeros(1, tokens + 1, d))
        hidden = d * int(config["mlp_ratio"])
        self.blocks = nn.ModuleList([Block(d, int(config["heads"]), hidden) for _ in range(int(config["layers"]))])
        self.norm = nn.LayerNorm(d, eps=1e-5)
        self.obs_proj = nn.Linear(d, int(config["embed_dim"]))
        self.action = ActionEncoder(
            int(config["action_dim"]), int(config["action_channels"]), int(config["horizon"]), d, int(config["embed_dim"])
        )
        self.logit_scale = nn.Parameter(torch.tensor([math.log(1.0 / float(config["init_temperature"]))]))
        #: The rest of ``cpm.json`` (normaliser, pair spec, checkpoint), set by ``from_export``.
        self.export: Dict[str, Any] = {}

    @classmethod
    def from_export(cls, folder: "str | pathlib.Path", map_location: str = "cpu") -> "Cpm":
        """The model of a ``touchline export cpm`` folder, its weights loaded."""
        from safetensors.torch import load_file

        folder = pathlib.Path(folder)
        config_path = folder / "cpm.json"
        try:
            document = json.loads(config_path.read_text())
        except (OSError, ValueError) as e:
            raise CpmExportError(f"{config_path}: {e}") from e
        if document.get("format") != "touchline-cpm":
            raise CpmExportError(f"{config_path}: format {document.get('format')!r}, expected 'touchline-cpm'")
        if document.get("format_version") != EXPORT_VERSION:
            raise CpmExportError(
                f"{config_path}: format_version {document.get('format_version')!r}, this client reads {EXPORT_VERSION}"
            )
        model = cls(document["cpm"])
        weights_path = folder / document.get("weights", {}).get("file", "model.safetensors")
        state = load_file(str(weights_path), device=map_location)
        missing, unexpected = model.load_state_dict(state, strict=False)
        # PyTorch's batch norms count their updates; burn's do not (nothing reads it here).
        missing = [k for k in missing if not k.endswith("num_batches_tracked")]
        if missing or unexpected:
            raise CpmExportError(
                f"{weights_path}: does not fit cpm.json's model: missing {missing[:5]}, unexpected {unexpected[:5]}"
            )
        model.export = {k: v for k, v in document.items() if k != "cpm"}
        return model

    def clamp_temperature(self) -> None:
        """Keeps ``logit_scale`` in ``[0, ln(max_logit_scale)]``, as touchline's trainer does
        after every optimiser step (OpenCLIP's clamp)."""
        with torch.no_grad():
            self.logit_scale.clamp_(0.0, math.log(float(self.config.get("max_logit_scale", 100.0))))

    def save_export(self, folder: "str | pathlib.Path", trained_steps: int) -> pathlib.Path:
        """Writes the model as a ``touchline export cpm`` folder (``touchline import cpm``
        brings it back as a checkpoint): its tensors (batch norms' update counts left out) and
        ``cpm.json`` as read, with ``trained_steps`` added to the steps taken since the
        checkpoint. ``folder`` must not exist or be empty; written under a temporary name."""
        from safetensors.torch import save_file
        import shutil

        folder = pathlib.Path(folder)
        if folder.exists() and any(folder.iterdir()):
            raise CpmExportError(f"{folder}: exists and is not empty")
        partial = folder.with_name(folder.name + ".partial")
        shutil.rmtree(partial, ignore_errors=True)
        partial.mkdir(parents=True)
        state = {
            k: v.detach().to(torch.float32).contiguous()
            for k, v in self.state_dict().items()
            if not k.endswith("num_batches_tracked")
        }
        save_file(state, str(partial / "model.safetensors"), metadata={"format": "pt"})
        document = dict(self.export)
        document.update(
            format="touchline-cpm",
            format_version=EXPORT_VERSION,
            cpm=self.config,
            trained_steps=int(document.get("trained_steps", 0)) + int(trained_steps),
        )
        (partial / "cpm.json").write_text(json.dumps(document, indent=2))
        if folder.exists():
            folder.rmdir()
        partial.rename(folder)
        return folder

    def observe(
        self,
        streams: Sequence[torch.Tensor] = (),
        force: Optional[torch.Tensor] = None,
        images: Optional[torch.Tensor] = None,
        embeddings: Optional[torch.Tensor] = None,
        batch: Optional[int] = None,
    ) -> torch.Tensor:
        """``O_t``, L2-normalised, ``[batch, embed_dim]``."""
        b = batch if batch is not None else self._batch(streams, force, images, embeddings)
        if len(streams) != len(self.encoders):
            raise ValueError(f"{len(streams)} streams given, the model reads {len(self.encoders)}")
        d = self.cls.shape[2]
        tokens = [self.cls.expand(b, 1, d)]
        if self.image is not None and images is not None:
            tokens.append(self.image(images).reshape(b, images.shape[0] // max(b, 1), d))
        if self.embedding is not None and embeddings is not None:
            tokens.append(self.embedding(embeddings))
        tokens.extend(encoder(data, b) for encoder, data in zip(self.encoders, streams))
        if self.force is not None and force is not None:
            tokens.append(self.force(force))
        x = torch.cat(tokens, dim=1) + self.pos
        for block in self.blocks:
            x = block(x)
        return l2_normalize(self.obs_proj(self.norm(x)[:, 0]))

    def act(self, actions: torch.Tensor) -> torch.Tensor:
        """``a_t``, L2-normalised, ``[batch, embed_dim]``."""
        return l2_normalize(self.action(actions))

    def score_chunks(self, observation: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``s = O_t . a_t`` per chunk, ``[batch]``: ``observation`` from ``observe``."""
        return (observation * self.act(actions)).sum(dim=1)

    def forward(self, actions: torch.Tensor, **observation: Any) -> torch.Tensor:
        """The scores of ``actions`` under the observation (``observe``'s arguments)."""
        return self.score_chunks(self.observe(**observation), actions)

    def _batch(self, streams, force, images, embeddings) -> int:
        """The batch the inputs hold: force and embeddings are ``[batch, ...]``; pixels
        ``[batch * n_obs, ...]`` (legacy images ``[batch * streams * n_obs, ...]``)."""
        if force is not None:
            return int(force.shape[0])
        if embeddings is not None:
            return int(embeddings.shape[0])
        n_obs = int(self.config["n_obs"])
        for encoder, data in zip(self.encoders, streams):
            return int(data.shape[0]) if encoder.cnn is None and encoder.resnet is None else int(data.shape[0]) // n_obs
        if images is not None:
            return int(images.shape[0]) // (n_obs * max(int(self.config["image_streams"]), 1))
        raise ValueError("no input to take the batch from")
