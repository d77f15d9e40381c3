"""The frozen image encoders of a CPM export, in PyTorch: camera and tactile images as they
come from the sensor, to the embeddings ``touchline embed`` stored and the CPM was trained on.

A CPM trained on embeddings (``touchline embed``, then a pair spec with ``embeddings``) reads
no pixels: on the robot, each image has to become the vector the store holds for it. That
takes the same encoder (the same weights: ``cpm.json`` names their sha256 per stream, and a
different file is refused at load) and the same preprocessing:

1. the store's training copy: the image resized to ``input_side`` x ``input_side`` (what
   ingest stores, 224 unless the ingest configuration said otherwise), aspect not kept;
2. ``touchline embed``'s resize to the encoder's ``side``;
3. ``/ 255``, then ImageNet's mean and standard deviation per channel.

Both resizes are fast_image_resize's bilinear convolution in 8-bit fixed point, which
``resize_square`` computes the same way in numpy (Pillow's ``BILINEAR`` rounds its weights
otherwise and does the passes in the other order: up to a grey level apart, which a DINOv2
embedding shows well above 1e-4); tests/cpm_torch.rs checks the resize byte for byte and this
module's embeddings against the store's table.

    encoders = FrozenEncoders.from_export("cpm-export", {"wrist": "dinov2-small/"})
    streams = encoders.streams(cpm, {"wrist": [[frame_t0, frame_t1]]})   # per sample, per step
    o = cpm.observe(streams=streams, force=force)

Needs torch, safetensors, and transformers (DINOv2) or torchvision (ResNet18):
``pip install touchline-client[encoders]``.
"""

from __future__ import annotations

import hashlib
import json
import math
import pathlib
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["EncoderMismatch", "FrozenEncoder", "FrozenEncoders", "IMAGENET_MEAN", "IMAGENET_STD", "resize_square"]

#: ImageNet's channel means and deviations (DINOv2's and torchvision's weights expect them).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class EncoderMismatch(ValueError):
    """An encoder that is not the one the export's stream was embedded by (or cannot be read),
    naming the stream, the file and what was expected."""


def sha256_of(path: pathlib.Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _round_half_away(x: float) -> int:
    """Rust's ``f64::round`` (half away from zero), not Python's half-to-even."""
    return int(math.floor(x + 0.5)) if x >= 0 else -int(math.floor(-x + 0.5))


def _coefficients(in_size: int, out_size: int) -> "tuple[np.ndarray, int]":
    """fast_image_resize's bilinear convolution weights from ``in_size`` to ``out_size``
    samples as an integer matrix ``[out, in]``, and their fixed-point precision (bits).

    The filter support widens with the reduction (``max(in / out, 1)``); each output's weights
    are normalised to sum to 1 in f64, then rounded to i16 at the largest precision that keeps
    the largest weight below 2^15 (fast_image_resize's ``Normalizer16``)."""
    scale = in_size / out_size
    filter_scale = max(scale, 1.0)
    radius = filter_scale
    recip = 1.0 / filter_scale
    rows: List["tuple[int, List[float]]"] = []
    for out_x in range(out_size):
        in_center = (out_x + 0.5) * scale
        x_min = int(max(math.floor(in_center - radius), 0.0))
        x_max = int(min(math.ceil(in_center + radius), float(in_size)))
        center = in_center - 0.5
        start, weights = x_min, []
        for x in range(x_min, x_max):
            w = max(1.0 - abs((x - center) * recip), 0.0)
            if x == start and w == 0.0:
                start += 1
            else:
                weights.append(w)
        total = 0.0
        for w in weights:
            total += w
        if total != 0.0:
            weights = [w / total for w in weights]
        rows.append((start, weights))
    max_weight = max([w for _, ws in rows for w in ws] + [0.0])
    precision = 0
    for candidate in range(22):
        precision = candidate
        if _round_half_away(max_weight * (1 << (candidate + 1))) >= 1 << 15:
            break
    matrix = np.zeros((out_size, in_size), dtype=np.int64)
    for out_x, (start, weights) in enumerate(rows):
        for k, w in enumerate(weights):
            matrix[out_x, start + k] = _round_half_away(w * (1 << precision))
    return matrix, precision


def _convolve(matrix: np.ndarray, precision: int, values: np.ndarray, axis: int) -> np.ndarray:
    moved = np.moveaxis(values.astype(np.int64), axis, 0)
    summed = np.tensordot(matrix, moved, axes=([1], [0])) + (1 << (precision - 1))
    return np.moveaxis(np.clip(summed >> precision, 0, 255).astype(np.uint8), 0, axis)


def resize_square(image: np.ndarray, side: int) -> np.ndarray:
    """``image`` (``[h, w, 3]`` uint8 RGB) resized to ``side`` x ``side`` exactly as touchline
    resizes (ingest's training copy, the sampler, ``touchline embed``: fast_image_resize's
    bilinear convolution on u8): the vertical pass first, then the horizontal, each in 8-bit
    fixed point with its own precision, rounded and clipped to u8 in between. An image of
    that size is returned as it is."""
    image = np.ascontiguousarray(image, dtype=np.uint8)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"an [h, w, 3] uint8 RGB image, got shape {image.shape}")
    h, w = image.shape[:2]
    out = image
    if h != side:
        out = _convolve(*_coefficients(h, side), out, axis=0)
    if w != side:
        out = _convolve(*_coefficients(w, side), out, axis=1)
    return out


class FrozenEncoder(nn.Module):
    """One stream's frozen encoder as ``cpm.json`` describes it (``frozen_encoder`` of the
    stream: ``kind``, ``weights_sha256``, ``side``, ``grid``, ``input_side``) with its weights.

    ``forward(pixels)`` takes normalised ``[n, 3, side, side]`` and gives ``[n, tokens,
    width]``: the pooled embedding (DINOv2's CLS token after the last layer norm, ResNet18's
    average-pooled ``layer4``), then, with a ``grid``, the patch tokens average-pooled to
    ``grid`` x ``grid`` (row-major), as ``touchline embed`` stores them."""

    def __init__(self, info: Mapping[str, Any], model: nn.Module):
        super().__init__()
        self.info = dict(info)
        self.kind = str(info["kind"])
        self.side = int(info["side"])
        self.grid = None if info.get("grid") is None else int(info["grid"])
        self.input_side = None if info.get("input_side") is None else int(info["input_side"])
        self.model = model.eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).reshape(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).reshape(1, 3, 1, 1), persistent=False)

    @classmethod
    def load(cls, info: Mapping[str, Any], path: "str | pathlib.Path", stream: str = "") -> "FrozenEncoder":
        """The encoder of ``info`` from ``path``: a transformers ``Dinov2Model`` folder
        (``config.json``, ``model.safetensors``) for ``dinov2``, a torchvision ``resnet18``
        state dict as safetensors for ``resnet18``. Its weights' sha256 must be
        ``info["weights_sha256"]``."""
        path = pathlib.Path(path)
        kind = info.get("kind")
        weights = path / "model.safetensors" if kind == "dinov2" else path
        try:
            got = sha256_of(weights)
        except OSError as e:
            raise EncoderMismatch(f"stream {stream!r}: {weights}: {e}") from e
        expected = info.get("weights_sha256")
        if got != expected:
            raise EncoderMismatch(
                f"stream {stream!r}: {weights} has sha256 {got}, but the CPM was trained on embeddings of "
                f"{kind} weights {expected}"
            )
        if kind == "dinov2":
            from transformers import Dinov2Model

            model = Dinov2Model.from_pretrained(str(path))
        elif kind == "resnet18":
            import torchvision
            from safetensors.torch import load_file

            model = torchvision.models.resnet18(weights=None)
            model.load_state_dict(load_file(str(path)), strict=True)
        else:
            raise EncoderMismatch(f"stream {stream!r}: encoder kind {kind!r}, expected dinov2 or resnet18")
        return cls(info, model)

    @property
    def tokens(self) -> int:
        return 1 + (self.grid * self.grid if self.grid else 0)

    def preprocess(self, images: Sequence[np.ndarray]) -> torch.Tensor:
        """Sensor images (``[h, w, 3]`` uint8 RGB, any size) to normalised ``[n, 3, side,
        side]``: the training copy's resize (``input_side``), ``touchline embed``'s (``side``),
        ImageNet's normalisation."""
        planes = []
        for image in images:
            if self.input_side is not None:
                image = resize_square(image, self.input_side)
            planes.append(resize_square(image, self.side))
        x = torch.from_numpy(np.stack(planes)).to(self.mean.device).permute(0, 3, 1, 2).float() / 255.0
        return (x - self.mean) / self.std

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        if self.kind == "dinov2":
            hidden = self.model(pixel_values=pixels).last_hidden_state
            pooled, patches = hidden[:, 0], hidden[:, 1:]
            b, p, d = patches.shape
            s = int(round(p**0.5))
            feature_map = patches.transpose(1, 2).reshape(b, d, s, s)
        else:
            m = self.model
            x = m.maxpool(m.relu(m.bn1(m.conv1(pixels))))
            feature_map = m.layer4(m.layer3(m.layer2(m.layer1(x))))
            pooled = feature_map.flatten(2).mean(dim=2)
        if not self.grid:
            return pooled.unsqueeze(1)
        b, d = feature_map.shape[:2]
        grid = F.adaptive_avg_pool2d(feature_map, (self.grid, self.grid)).reshape(b, d, -1).transpose(1, 2)
        return torch.cat([pooled.unsqueeze(1), grid], dim=1)

    @torch.no_grad()
    def embed(self, images: Sequence[np.ndarray]) -> torch.Tensor:
        """Sensor images to ``[n, tokens, width]`` (what the embeddings table holds)."""
        return self(self.preprocess(images))


class FrozenEncoders(nn.Module):
    """The frozen encoders of every stream a CPM export reads as embeddings."""

    def __init__(self, encoders: Mapping[str, FrozenEncoder], config: Mapping[str, Any]):
        super().__init__()
        self.encoders = nn.ModuleDict(dict(encoders))
        self.config = dict(config)

    @classmethod
    def from_export(cls, folder: "str | pathlib.Path", paths: Mapping[str, "str | pathlib.Path"]) -> "FrozenEncoders":
        """The encoders of the export's embedding streams, each from ``paths[stream]`` (a
        path may serve several streams: the same weights). Every such stream must be given,
        and every weights file must be the one ``cpm.json`` names."""
        config_path = pathlib.Path(folder) / "cpm.json"
        try:
            config = json.loads(config_path.read_text())["cpm"]
        except (OSError, ValueError, KeyError) as e:
            raise EncoderMismatch(f"{config_path}: {e}") from e
        encoders: Dict[str, FrozenEncoder] = {}
        for stream in config.get("streams") or []:
            if stream["input"]["kind"] != "embeddings":
                continue
            name = stream["name"]
            info = stream.get("frozen_encoder")
            if info is None:
                raise EncoderMismatch(
                    f"{config_path}: stream {name!r} names no frozen encoder (a checkpoint of an earlier build: "
                    "train it again to record the encoder's weights)"
                )
            if name not in paths:
                raise EncoderMismatch(
                    f"{config_path}: stream {name!r} is read as {info['kind']} embeddings: give its weights "
                    f"(sha256 {info['weights_sha256']})"
                )
            encoders[name] = FrozenEncoder.load(info, paths[name], stream=name)
            tokens = int(stream["input"]["tokens"])
            if encoders[name].tokens != tokens:
                raise EncoderMismatch(
                    f"{config_path}: stream {name!r}: {tokens} tokens per image, the encoder gives {encoders[name].tokens}"
                )
        return cls(encoders, config)

    @torch.no_grad()
    def streams(self, images: Mapping[str, Sequence[Sequence[np.ndarray]]],
                pixels: Optional[Mapping[str, torch.Tensor]] = None) -> List[torch.Tensor]:
        """``Cpm.observe``'s ``streams`` from sensor images: ``images[stream][sample][step]``
        (``n_obs`` steps per sample) for the embedding streams; ``pixels[stream]`` (normalised
        ``[batch * n_obs, 3, side, side]``) for the streams the CPM reads as pixels."""
        out: List[torch.Tensor] = []
        n_obs = int(self.config["n_obs"])
        for stream in self.config.get("streams") or []:
            name = stream["name"]
            if stream["input"]["kind"] != "embeddings":
                if pixels is None or name not in pixels:
                    raise ValueError(f"stream {name!r} is read as pixels: give pixels[{name!r}]")
                out.append(pixels[name])
                continue
            samples = images[name]
            if any(len(steps) != n_obs for steps in samples):
                raise ValueError(f"stream {name!r}: {n_obs} images per sample (n_obs)")
            flat = [image for steps in samples for image in steps]
            encoder = self.encoders[name]
            tokens = encoder.embed(flat)
            if tokens.shape[2] != int(stream["input"]["width"]):
                raise EncoderMismatch(
                    f"stream {name!r}: the encoder gives {tokens.shape[2]} values per token, the CPM reads "
                    f"{stream['input']['width']}"
                )
            out.append(tokens.reshape(len(samples), n_obs * encoder.tokens, tokens.shape[2]))
        return out
