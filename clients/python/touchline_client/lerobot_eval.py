"""A lerobot Diffusion Policy with and without TouchGuide on a LeRobot dataset's episodes.

The pieces a lab needs to see what a CPM does to its policy before a robot does: the CPM's
observation from a dataset frame as touchline would have served it (``cpm_observation``), a
small Diffusion Policy over the dataset's cameras and state (``small_diffusion_policy``,
``train_briefly``), and the chunks one observation gets with and without guidance from the
same noise (``guided_chunks``). ``examples/touchguide_episode.py`` runs them over an episode;
tests/python/contact_choice.py is the task-level check built on them.

Needs lerobot (0.6) with its Diffusion Policy, torch and safetensors.
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from .cpm import Cpm
from .encoders import IMAGENET_MEAN, IMAGENET_STD, FrozenEncoders, resize_square
from .guidance import ActionMap, FeasibilityGradient, TouchGuide

__all__ = ["chunk_scores", "cpm_observation", "delta_timestamps", "guided_chunks", "small_diffusion_policy",
           "train_briefly"]

#: The side of the store's training copies (ingest's default), what a stream's pixels were
#: resized from.
STORE_SIDE = 224


def _uint8_frames(frames: torch.Tensor) -> List[np.ndarray]:
    """lerobot's float CHW frames in [0, 1] back to the uint8 HWC images they decoded from."""
    return [(f.permute(1, 2, 0).numpy() * 255.0).round().clip(0, 255).astype(np.uint8) for f in frames]


def cpm_observation(cpm: Cpm, item: Dict[str, Any], encoders: Optional[FrozenEncoders] = None,
                    store_side: int = STORE_SIDE) -> torch.Tensor:
    """``O_t`` (``[1, embed_dim]``) of one LeRobotDataset sample holding ``n_obs`` steps of each
    of the CPM's streams (``observation.images.<stream>``) and force sensors
    (``observation.force.<sensor>``, in the dataset's feature order, as touchline's export
    writes the store's sensors): pixels as touchline serves them (the training copy, then the
    CPM's side, ImageNet-normalised), embeddings through the export's frozen encoders."""
    config = cpm.config
    n_obs = int(config["n_obs"])
    mean = torch.tensor(IMAGENET_MEAN).reshape(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).reshape(1, 3, 1, 1)
    streams: List[torch.Tensor] = []
    for stream in config.get("streams") or []:
        name = stream["name"]
        key = f"observation.images.{name}"
        if key not in item:
            raise KeyError(f"the CPM reads stream {name!r}: the sample has no {key}")
        frames = _uint8_frames(item[key].reshape(n_obs, *item[key].shape[-3:]))
        if stream["input"]["kind"] == "pixels":
            side = int(config["image_side"])
            pixels = np.stack([resize_square(resize_square(f, store_side), side) for f in frames])
            x = torch.from_numpy(pixels).permute(0, 3, 1, 2).float() / 255.0
            streams.append((x - mean) / std)
        else:
            if encoders is None:
                raise ValueError(f"stream {name!r} is read as embeddings: give the export's FrozenEncoders")
            tokens = encoders.encoders[name].embed(frames)  # [n_obs, tokens, width]
            streams.append(tokens.reshape(1, n_obs * tokens.shape[1], tokens.shape[2]))
    force = None
    sensors = int(config.get("force_sensors", 0))
    if config.get("use_force", True) and sensors > 0:
        keys = [k for k in item if k.startswith("observation.force.") and not k.endswith("_is_pad")]
        if len(keys) != sensors:
            raise KeyError(f"the CPM reads {sensors} force sensors, the sample has {keys}")
        fields = torch.stack([item[k].reshape(n_obs, -1) for k in keys], dim=1)  # [n_obs, sensors, 2100]
        force = fields.reshape(1, n_obs * sensors, -1)
    with torch.no_grad():
        return cpm.observe(streams=streams, force=force, batch=1)


def delta_timestamps(keys: Sequence[str], fps: float, n_obs: int, horizon: int) -> Dict[str, List[float]]:
    """lerobot's ``delta_timestamps`` for a Diffusion Policy: ``n_obs`` steps of each
    observation key, ``horizon`` actions from ``n_obs - 1`` frames back."""
    dt = 1.0 / fps
    out = {k: [i * dt for i in range(1 - n_obs, 1)] for k in keys if k != "action"}
    out["action"] = [i * dt for i in range(1 - n_obs, 1 - n_obs + horizon)]
    return out


def small_diffusion_policy(meta, n_obs: int = 2, horizon: int = 16, n_action_steps: int = 8,
                           inference_steps: int = 10, scheduler: str = "DDIM"):
    """A small lerobot ``DiffusionPolicy`` over the dataset's cameras and state (no touch:
    the CPM brings that), its pre- and post-processors from the dataset's statistics, and its
    input features. Random initialisation (seed the global generator first)."""
    from lerobot.configs.types import FeatureType
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.utils.feature_utils import dataset_to_policy_features

    features = dataset_to_policy_features(meta.features)
    inputs = {k: f for k, f in features.items() if f.type in (FeatureType.VISUAL, FeatureType.STATE)}
    config = DiffusionConfig(
        input_features=inputs,
        output_features={"action": features["action"]},
        horizon=horizon, n_obs_steps=n_obs, n_action_steps=n_action_steps,
        crop_shape=None, pretrained_backbone_weights=None, use_group_norm=True,
        down_dims=(64, 128), diffusion_step_embed_dim=64, spatial_softmax_num_keypoints=8,
        num_train_timesteps=100, num_inference_steps=inference_steps, noise_scheduler_type=scheduler,
        device="cpu",
    )
    policy = DiffusionPolicy(config)
    pre, post = make_pre_post_processors(config, dataset_stats=meta.stats)
    return policy, pre, post, inputs


def train_briefly(policy, pre, dataset, steps: int, batch_size: int = 32, seed: int = 0,
                  skip_episodes: Sequence[int] = ()) -> List[float]:
    """``steps`` AdamW steps (lr 1e-3) of the policy's own loss on random batches of the
    dataset's samples (each read once through lerobot, then drawn from memory), leaving out
    ``skip_episodes``. Returns the losses."""
    skip = set(int(e) for e in skip_episodes)
    items = [item for item in (dataset[i] for i in range(len(dataset))) if int(item["episode_index"]) not in skip]
    if not items:
        raise ValueError("no sample to train on")
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-3, weight_decay=1e-6)
    generator = torch.Generator().manual_seed(seed)
    policy.train()
    losses = []
    for _ in range(steps):
        picks = torch.randint(len(items), (batch_size,), generator=generator).tolist()
        batch = torch.utils.data.default_collate([items[i] for i in picks])
        loss, _ = policy.forward(pre(batch))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    policy.eval()
    return losses


def guided_chunks(policy, pre, post, cpm: Cpm, observation: torch.Tensor, item: Dict[str, Any],
                  inputs: Sequence[str], settings: Sequence[Tuple[str, float, int]], draws: int = 8,
                  seed: int = 0, action_map: Optional[ActionMap] = None) -> Dict[str, Tuple[torch.Tensor, float]]:
    """For each ``(name, eta, k_tg)`` the ``draws`` chunks (raw actions, ``[draws, horizon,
    action_dim]``) the policy samples for ``item``'s observation from the same noise, and
    their mean CPM score; ``k_tg = 0`` is the policy unguided."""
    def observation_fn(batch: Dict[str, Any]) -> torch.Tensor:
        rows = next(v.shape[0] for k, v in batch.items() if k.startswith("observation.") and torch.is_tensor(v))
        return observation.expand(rows, -1)

    guide = TouchGuide(policy, cpm, observation_fn, eta=0.0, k_tg=0, action_map=action_map)
    batch = pre({k: item[k].unsqueeze(0).expand(draws, *item[k].shape) for k in inputs})
    action_dim = int(policy.config.output_features["action"].shape[0])
    noise = torch.randn(draws, policy.config.horizon, action_dim, generator=torch.Generator().manual_seed(seed))
    out = {}
    for name, eta, k_tg in settings:
        guide.eta, guide.k_tg = float(eta), int(k_tg)
        normalised = guide.sample_chunk(batch, noise=noise.clone())
        with torch.no_grad():
            score = float(guide.feasibility(batch).scores(normalised).mean())
        out[name] = (post(normalised), score)
    return out


def chunk_scores(cpm: Cpm, observation: torch.Tensor, chunks: torch.Tensor, pre, item: Dict[str, Any],
                 inputs: Sequence[str], start: int, action_map: Optional[ActionMap] = None) -> torch.Tensor:
    """The CPM's scores of raw action chunks (``[n, horizon, action_dim]``, the policy's chunk
    from ``n_obs - 1`` frames back, normalised by the policy's pre-processor) under
    ``item``'s observation."""
    n = chunks.shape[0]
    batch = {k: item[k].unsqueeze(0).expand(n, *item[k].shape) for k in inputs}
    normalised = pre({**batch, "action": chunks})["action"]
    with torch.no_grad():
        return FeasibilityGradient(cpm, observation.expand(chunks.shape[0], -1), start, action_map).scores(normalised)
