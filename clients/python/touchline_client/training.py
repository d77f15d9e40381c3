"""Training a CPM export in PyTorch, as ``touchline train cpm`` trains it: where the GPUs are.

The model is ``touchline_client.cpm.Cpm.from_export`` (an export of a checkpoint, or of a
model ``touchline train cpm --max-steps 0`` initialised), the batches come from the
service's batch stream (``BatchDataset``) with the pair spec the export records (its training
split, its normaliser, the noise tied to the run), and every step is the burn trainer's:

- the loss: symmetric InfoNCE on the noised chunks, same-episode pairs nearer than the spec's
  ``min_dt`` frames left out of both softmaxes (``info_nce``);
- AdamW with the run's ``lr``, ``weight_decay`` and burn's defaults (betas 0.9 / 0.999,
  epsilon 1e-5, decoupled decay ``w -= lr * weight_decay * w``);
- the schedule: linear warm-up over ``warmup_ratio`` of all steps, then a cosine to 0 (Hugging
  Face's ``get_cosine_schedule_with_warmup``), over ``epochs x min(steps_per_epoch, batches)``;
- ``grad_clip_norm``: each parameter's gradient clipped to that L2 norm on its own (burn's
  ``GradientClipping::Norm``, which is not ``clip_grad_norm_``'s global norm);
- the temperature clamped to ``[0, ln(max_logit_scale)]`` after every step;
- validation at each epoch's end on the held-out episodes, clean chunks, no noise.

tests/cpm_torch.rs runs the same steps in burn and here over a live server and compares the
losses step by step. ``Cpm.save_export`` writes the result; ``touchline import cpm`` makes it
a checkpoint again.

    python -m touchline_client.training --url http://host:8080 --token T \\
        --export cpm-init --out cpm-trained [--epochs N] [--device cuda]
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
from typing import Any, Callable, Dict, Iterable, List, Optional, Tuple

import numpy as np
import torch

from .cpm import Cpm, FORCE_FIELD_VALUES, info_nce

__all__ = ["CpmTrainer", "batch_inputs", "learning_rate", "main", "near_frame_mask"]

#: burn's AdamW defaults (``AdamWConfig``), which touchline's trainer does not change.
BETAS = (0.9, 0.999)
EPSILON = 1e-5


def learning_rate(peak: float, step: int, warmup: int, total: int) -> float:
    """Linear warm-up from 0, then a cosine to 0 (``touchline_train::learning_rate``)."""
    if step < warmup:
        return peak * step / max(warmup, 1)
    progress = (step - warmup) / max(total - warmup, 1)
    return peak * 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))


def near_frame_mask(episodes: np.ndarray, frames: torch.Tensor, min_dt: int) -> torch.Tensor:
    """The false-negative mask of docs/FORMAT.md: ``(i, j)`` true where ``i != j`` come from
    one episode nearer than ``min_dt`` frames."""
    same = torch.from_numpy(np.asarray(episodes)[:, None] == np.asarray(episodes)[None, :])
    f = frames.to(torch.int64)
    near = (f[:, None] - f[None, :]).abs() < int(min_dt)
    return same & near & ~torch.eye(len(f), dtype=torch.bool)


def batch_inputs(cpm: Cpm, batch: Dict[str, Any], action: str = "noised_action",
                 device: "torch.device | str" = "cpu") -> Tuple[Dict[str, Any], torch.Tensor, torch.Tensor]:
    """``Cpm.observe``'s arguments, the action chunks and the false-negative mask of one pair
    batch (``touchline_client.torch.to_tensors``), as the burn trainer reads it: pixels
    ImageNet-normalised ``[batch * n_obs, 3, side, side]``, embeddings ``[batch, n_obs *
    tokens, width]``, force fields ``[batch, n_obs * sensors, 2100]``."""
    from .encoders import IMAGENET_MEAN, IMAGENET_STD

    config = cpm.config
    streams_config = config.get("streams") or []
    if not streams_config:
        raise ValueError("a checkpoint of an earlier build (no `streams` in cpm.json): train it with touchline")
    n_obs = int(config["n_obs"])
    b = int(batch[action].shape[0])
    mean = torch.tensor(IMAGENET_MEAN, device=device).reshape(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=device).reshape(1, 3, 1, 1)
    streams: List[torch.Tensor] = []
    for stream in streams_config:
        name = stream["name"]
        if stream["input"]["kind"] == "pixels":
            column = batch[f"observation.images.{name}"].to(device)
            side = column.shape[-2]
            pixels = column.reshape(b * n_obs, side, side, 3).permute(0, 3, 1, 2).float() / 255.0
            streams.append((pixels - mean) / std)
        else:
            column = batch[f"observation.embeddings.{name}"].to(device)
            streams.append(column.reshape(b, n_obs * int(stream["input"]["tokens"]), int(stream["input"]["width"])))
    force = None
    if config.get("use_force", True) and int(config.get("force_sensors", 0)) > 0:
        force = batch["observation.force_fields"].to(device).reshape(b, -1, FORCE_FIELD_VALUES)
    actions = batch[action].to(device).reshape(b, int(config["horizon"]), int(config["action_dim"]))
    spec = cpm.export.get("spec", {})
    mask = near_frame_mask(batch["episode_id"], batch["frame_index"], int(spec.get("min_dt", 0))).to(device)
    return dict(streams=streams, force=force, batch=b), actions, mask


def clip_each_gradient(parameters: Iterable[torch.nn.Parameter], max_norm: float) -> None:
    """burn's ``GradientClipping::Norm``: each gradient times ``min(1, max_norm / (norm +
    tiny))`` of its own L2 norm (``tiny`` f32's smallest normal, as burn adds)."""
    tiny = torch.finfo(torch.float32).tiny
    for p in parameters:
        if p.grad is None:
            continue
        norm = p.grad.pow(2).sum().sqrt()
        p.grad.mul_((max_norm / (norm + tiny)).clamp_max(1.0))


class CpmTrainer:
    """The burn trainer's steps on a PyTorch ``Cpm`` (the run's configuration from
    ``cpm.export["train"]``; ``steps_per_epoch`` the batches of one epoch after the cap)."""

    def __init__(self, cpm: Cpm, steps_per_epoch: int, epochs: Optional[int] = None,
                 device: "torch.device | str" = "cpu"):
        train = cpm.export.get("train") or {}
        self.cpm = cpm.to(device)
        self.device = device
        self.lr = float(train.get("lr", 1e-5))
        self.weight_decay = float(train.get("weight_decay", 0.0))
        self.warmup_ratio = float(train.get("warmup_ratio", 0.05))
        self.grad_clip_norm = train.get("grad_clip_norm")
        self.epochs = int(epochs if epochs is not None else train.get("epochs", 1))
        self.steps_per_epoch = int(steps_per_epoch)
        self.total_steps = self.steps_per_epoch * self.epochs
        self.warmup = int(round(self.warmup_ratio * self.total_steps))
        self.step_count = 0
        self.optimizer = torch.optim.AdamW(cpm.parameters(), lr=0.0, betas=BETAS, eps=EPSILON,
                                           weight_decay=self.weight_decay)

    def step(self, batch: Dict[str, Any]) -> Dict[str, float]:
        """One optimiser step on a pair batch: its loss (before the step) and learning rate."""
        self.cpm.train()
        observation, actions, mask = batch_inputs(self.cpm, batch, "noised_action", self.device)
        loss, _ = info_nce(self.cpm.observe(**observation), self.cpm.act(actions), self.cpm.logit_scale, mask)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"training loss {float(loss)} at step {self.step_count}")
        lr = learning_rate(self.lr, self.step_count, self.warmup, self.total_steps)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.grad_clip_norm is not None:
            clip_each_gradient(self.cpm.parameters(), float(self.grad_clip_norm))
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.optimizer.step()
        self.cpm.clamp_temperature()
        self.step_count += 1
        return {"kind": "train", "step": self.step_count, "loss": float(loss.detach()), "lr": lr,
                "logit_scale": float(self.cpm.logit_scale.detach().reshape(-1)[0])}

    @torch.no_grad()
    def validate(self, batches: Iterable[Dict[str, Any]], limit: Optional[int] = None) -> Dict[str, float]:
        """Loss and top-1 retrieval accuracy on clean chunks (the trainer's validation)."""
        self.cpm.eval()
        totals = {"loss": 0.0, "accuracy_o_to_a": 0.0, "accuracy_a_to_o": 0.0, "chance": 0.0}
        n = 0
        for batch in batches:
            if limit is not None and n >= limit:
                break
            observation, actions, mask = batch_inputs(self.cpm, batch, "action", self.device)
            loss, similarity = info_nce(self.cpm.observe(**observation), self.cpm.act(actions),
                                        self.cpm.logit_scale, mask)
            rows = torch.arange(similarity.shape[0], device=similarity.device)
            totals["loss"] += float(loss)
            totals["accuracy_o_to_a"] += float((similarity.argmax(dim=1) == rows).float().mean())
            totals["accuracy_a_to_o"] += float((similarity.argmax(dim=0) == rows).float().mean())
            totals["chance"] += 1.0 / max(similarity.shape[0], 1)
            n += 1
        return {"kind": "validation", "step": self.step_count, **{k: v / max(n, 1) for k, v in totals.items()}}


def validation_spec(spec: Dict[str, Any]) -> Optional[Dict[str, Any]]:
    """The run's held-out side: the training spec with the holdout's other part and no noise
    (``touchline_train::train_cpm``); none where nothing was held out."""
    holdout = (spec.get("episodes") or {}).get("holdout")
    if not holdout:
        return None
    out = json.loads(json.dumps(spec))
    out["episodes"]["holdout"]["part"] = "validation"
    out.setdefault("noise", {})["max_fraction"] = 0.0
    return out


def train(cpm: Cpm, client, *, epochs: Optional[int] = None, max_steps: Optional[int] = None,
          device: "torch.device | str" = "cpu", version: Optional[int] = None,
          on_metrics: Callable[[Dict[str, Any]], None] = lambda m: None) -> CpmTrainer:
    """Trains ``cpm`` over ``client``'s batch stream of the export's spec, epoch by epoch as
    ``touchline train cpm`` does (``steps_per_epoch`` caps each epoch; validation at the end
    of each when the spec holds episodes out)."""
    from .torch import BatchDataset

    spec = cpm.export.get("spec")
    if spec is None:
        raise ValueError("the export records no pair spec")
    train_config = cpm.export.get("train") or {}
    per_epoch = client.shard_batches(spec, version=version)
    cap = train_config.get("steps_per_epoch")
    per_epoch = min(per_epoch, int(cap)) if cap is not None else per_epoch
    trainer = CpmTrainer(cpm, per_epoch, epochs=epochs, device=device)
    held_out = validation_spec(spec)
    for epoch in range(trainer.epochs):
        dataset = BatchDataset(client, spec, epoch=epoch, version=version, rank=0, world_size=1)
        for k, batch in enumerate(dataset):
            if k >= per_epoch or (max_steps is not None and trainer.step_count >= max_steps):
                break
            metrics = trainer.step(batch)
            metrics["epoch"] = epoch
            on_metrics(metrics)
        if held_out is not None:
            batches = BatchDataset(client, held_out, epoch=0, version=version, rank=0, world_size=1)
            metrics = trainer.validate(batches, limit=train_config.get("validation_batches"))
            metrics["epoch"] = epoch
            on_metrics(metrics)
        if max_steps is not None and trainer.step_count >= max_steps:
            break
    return trainer


def main(argv: Optional[List[str]] = None) -> int:
    from . import Client

    parser = argparse.ArgumentParser(prog="python -m touchline_client.training", description=__doc__.split("\n\n")[0])
    parser.add_argument("--url", required=True, help="the service, e.g. http://127.0.0.1:8080")
    parser.add_argument("--token", required=True, help="a reader token")
    parser.add_argument("--export", required=True, type=pathlib.Path, help="a `touchline export cpm` folder")
    parser.add_argument("--out", required=True, type=pathlib.Path, help="the trained model's export folder")
    parser.add_argument("--epochs", type=int, help="epochs (default: the run's)")
    parser.add_argument("--max-steps", type=int, help="stop after this many steps")
    parser.add_argument("--version", type=int, help="the store version (default: latest)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--metrics", type=pathlib.Path, help="write each step's metrics here (JSON lines)")
    args = parser.parse_args(argv)
    cpm = Cpm.from_export(args.export)
    sink = open(args.metrics, "w") if args.metrics else None

    def report(metrics: Dict[str, Any]) -> None:
        line = json.dumps(metrics)
        print(line, flush=True)
        if sink is not None:
            sink.write(line + "\n")
            sink.flush()

    trainer = train(cpm, Client(args.url, args.token), epochs=args.epochs, max_steps=args.max_steps,
                    device=args.device, version=args.version, on_metrics=report)
    if sink is not None:
        sink.close()
    trainer.cpm.to("cpu").save_export(args.out, trained_steps=trainer.step_count)
    print(json.dumps({"out": str(args.out), "steps": trainer.step_count}), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
