"""TouchGuide (the paper's Alg. 1) for LeRobot's policies, with a touchline CPM.

The CPM's feasibility score ``s = O_t . a_t`` steers a pre-trained policy's sampling loop on
its last ``k_tg`` steps, through the gradient of ``s`` with respect to the noisy action chunk:

- Diffusion Policy (DDPM or DDIM, epsilon prediction):
  ``eps_hat = eps - eta * sqrt(1 - alpha_bar_t) * grad_A s`` (for ``prediction_type="sample"``
  the same correction expressed on the predicted clean chunk);
- pi0-style flow matching (t = 1 is noise, Euler steps to t = 0):
  ``v_hat = v - eta * t / (1 - t) * grad_A s``, never at t = 1 (where the factor is unbounded;
  the paper's listing has no guard).

The loops are lerobot's own: ``TouchGuide`` wraps the policy's U-Net for the length of a call,
so ``DiffusionModel.conditional_sample`` runs unchanged (lerobot 0.6.1), and
``guided_euler_integrate`` calls ``lerobot.policies.common.flow_matching.euler_integrate``
(the loop of pi0/pi0.5's ``sample_actions`` in lerobot 0.6.1) with a guided velocity function.
With ``k_tg = 0`` both return bit for bit what the policy returns.

    cpm = Cpm.from_export("cpm-export").eval()
    guided = TouchGuide(policy, cpm, observation_fn, eta=1.0, k_tg=10,
                        action_map=ActionMap.between(cpm, policy_stats, "MIN_MAX"))
    action = guided.select_action(observation)        # the policy's interface

Which CPM steps a policy chunk covers: Diffusion Policy's chunk starts ``n_obs_steps - 1``
frames before the current one and the CPM's at the current frame, so the CPM scores the
``cpm_horizon`` steps from ``n_obs_steps - 1`` (touchline_train::PolicyChunk); a pi0 chunk
starts at the current frame (``start=0``).
"""

from __future__ import annotations

import contextlib
import math
from typing import Any, Callable, Dict, Iterator, Optional, Sequence

import torch
from torch import nn

from .cpm import Cpm

__all__ = [
    "ActionMap",
    "FeasibilityGradient",
    "TouchGuide",
    "guided_euler_integrate",
    "lerobot_affine",
]

#: lerobot's epsilon (``lerobot.processor.normalize_processor``).
LEROBOT_EPS = 1e-8

#: Action spaces whose chunks are the policy's (absolute): a chunk maps into the CPM's by an
#: affine map per value. The relative spaces need the current pose or joints as well.
ABSOLUTE_SPACES = ("ee_absolute", "joints")


def lerobot_affine(stats: Dict[str, Any], mode: str, feature: str = "action"):
    """lerobot's normalisation of ``feature`` as ``x_n = scale * x + offset`` (per value), from
    ``meta/stats.json``'s statistics and a ``NormalizationMode`` name: ``MIN_MAX`` and the
    quantile modes map to [-1, 1], ``MEAN_STD`` to z-scores, ``IDENTITY`` leaves the values."""
    s = stats[feature]
    mode = mode.upper()

    def vector(key: str) -> torch.Tensor:
        return torch.as_tensor(s[key], dtype=torch.float32).flatten()

    if mode in ("MIN_MAX", "QUANTILES", "QUANTILE10"):
        lo_key, hi_key = {"MIN_MAX": ("min", "max"), "QUANTILES": ("q01", "q99"), "QUANTILE10": ("q10", "q90")}[mode]
        lo, hi = vector(lo_key), vector(hi_key)
        denom = hi - lo
        denom = torch.where(denom == 0, torch.full_like(denom, LEROBOT_EPS), denom)
        scale = 2.0 / denom
        return scale, -1.0 - scale * lo
    if mode == "MEAN_STD":
        mean, std = vector("mean"), vector("std")
        scale = 1.0 / (std + LEROBOT_EPS)
        return scale, -mean * scale
    if mode == "IDENTITY":
        n = len(vector("min" if "min" in s else "mean"))
        return torch.ones(n), torch.zeros(n)
    raise ValueError(f"normalisation mode {mode!r}: expected MIN_MAX, QUANTILES, QUANTILE10, MEAN_STD or IDENTITY")


class ActionMap(nn.Module):
    """A policy's normalised chunk to the CPM's normalised chunk, value by value:
    ``a_cpm = scale * a_policy + offset`` (both normalisers invert to the same raw actions).
    Differentiable, so the CPM's gradient comes back to the policy's space by autograd
    (``scale * grad_cpm``)."""

    def __init__(self, scale: torch.Tensor, offset: torch.Tensor):
        super().__init__()
        self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32).flatten())
        self.register_buffer("offset", torch.as_tensor(offset, dtype=torch.float32).flatten())

    @classmethod
    def identity(cls, action_dim: int) -> "ActionMap":
        """For a CPM trained with the policy's own normaliser (``touchline train cpm`` with the
        policy's statistics imported): the spaces are the same."""
        return cls(torch.ones(action_dim), torch.zeros(action_dim))

    @classmethod
    def between(cls, cpm: Cpm, policy_stats: Dict[str, Any], mode: str, feature: str = "action") -> "ActionMap":
        """From the policy's lerobot statistics and mode to the normaliser in the CPM's
        ``cpm.json``. Refuses a CPM whose action space is relative (its chunks are not the
        policy's actions) or whose width differs from the policy's."""
        spec = cpm.export.get("spec") or {}
        space = spec.get("action_space", "ee_pose")
        if space not in ABSOLUTE_SPACES:
            raise ValueError(
                f"the CPM's action space is {space!r}, relative to the current pose or joints: "
                f"train it in the policy's space ({' or '.join(ABSOLUTE_SPACES)}) to guide that policy"
            )
        normalizer = cpm.export.get("normalizer")
        if not normalizer:
            raise ValueError("cpm.json has no action normaliser: the checkpoint was trained without one")
        c_scale = torch.as_tensor(normalizer["scale"], dtype=torch.float32)
        c_offset = torch.as_tensor(normalizer["offset"], dtype=torch.float32)
        p_scale, p_offset = lerobot_affine(policy_stats, mode, feature)
        if p_scale.shape != c_scale.shape:
            raise ValueError(
                f"the policy's {feature!r} has {len(p_scale)} values, the CPM's normaliser {len(c_scale)}"
            )
        # a = (a_p - p_o) / p_s;  a_c = c_s * a + c_o
        ratio = c_scale / p_scale
        return cls(ratio, c_offset - ratio * p_offset)

    def forward(self, chunk: torch.Tensor) -> torch.Tensor:
        return chunk * self.scale + self.offset


class FeasibilityGradient:
    """``grad_A s`` for a policy chunk ``A`` ``[batch, policy_horizon, action_dim]``: the CPM
    scores the ``cpm_horizon`` steps from ``start`` (mapped into its space); the gradient of the
    other steps is zero. ``observation`` is ``O_t`` (``Cpm.observe``), computed once per chunk."""

    def __init__(self, cpm: Cpm, observation: torch.Tensor, start: int = 0, action_map: Optional[ActionMap] = None):
        self.cpm = cpm
        self.observation = observation.detach()
        self.start = start
        self.horizon = int(cpm.config["horizon"])
        self.action_map = action_map
        self.calls = 0

    def scores(self, chunk: torch.Tensor) -> torch.Tensor:
        window = chunk[:, self.start : self.start + self.horizon]
        if window.shape[1] != self.horizon:
            raise ValueError(
                f"a chunk of {chunk.shape[1]} steps from step {self.start} holds no {self.horizon} steps for the CPM"
            )
        if self.action_map is not None:
            window = self.action_map(window)
        return self.cpm.score_chunks(self.observation, window)

    def __call__(self, chunk: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        with torch.enable_grad():
            x = chunk.detach().to(torch.float32).requires_grad_(True)
            (grad,) = torch.autograd.grad(self.scores(x).sum(), x)
        return grad.to(chunk.dtype)


class _GuidedUnet(nn.Module):
    """The policy's U-Net, with Alg. 1's correction of its prediction on the guided timesteps."""

    def __init__(self, unet: nn.Module, scheduler, guide: "TouchGuide"):
        super().__init__()
        self.inner = unet
        self.scheduler = scheduler
        self.guide = guide

    def forward(self, sample: torch.Tensor, timestep, global_cond=None) -> torch.Tensor:
        out = self.inner(sample, timestep, global_cond=global_cond)
        t = int(timestep[0]) if torch.is_tensor(timestep) and timestep.ndim > 0 else int(timestep)
        if not self.guide._guided(t):
            return out
        gradient = self.guide._gradient()(sample)
        alpha_bar = self.scheduler.alphas_cumprod[t].to(device=out.device, dtype=out.dtype)
        eta = self.guide.eta
        prediction = self.scheduler.config.prediction_type
        if prediction == "epsilon":
            return out - eta * torch.sqrt(1 - alpha_bar) * gradient
        if prediction == "sample":
            # The same correction, on the predicted clean chunk: x0_hat = x0 + eta (1 - abar) / sqrt(abar) g.
            return out + eta * (1 - alpha_bar) / torch.sqrt(alpha_bar) * gradient
        raise ValueError(f"prediction_type {prediction!r}: TouchGuide corrects epsilon or sample predictions")


class TouchGuide(nn.Module):
    """A lerobot ``DiffusionPolicy`` guided by a CPM, with the policy's interface
    (``select_action``, ``predict_action_chunk``, ``reset``).

    ``observation_fn(batch) -> O_t`` encodes the observation the policy is given (the CPM's
    inputs come from the robot's streams: touchline's batches, or raw images through the
    encoders of ``cpm.json``'s spec); it is called once per predicted chunk, and only where a
    step is guided. ``k_tg`` is the number of final denoising steps guided (Alg. 1's
    ``K_TouchGuide``; 0: the policy unchanged). ``action_map`` takes the policy's normalised
    chunk into the CPM's space (none: the same space)."""

    def __init__(
        self,
        policy: nn.Module,
        cpm: Cpm,
        observation_fn: Callable[[Dict[str, torch.Tensor]], torch.Tensor],
        eta: float,
        k_tg: int,
        action_map: Optional[ActionMap] = None,
        start: Optional[int] = None,
    ):
        super().__init__()
        if eta < 0 or k_tg < 0:
            raise ValueError(f"eta {eta} and k_tg {k_tg} must be at least 0")
        self.policy = policy
        self.cpm = cpm
        self.observation_fn = observation_fn
        self.eta = float(eta)
        self.k_tg = int(k_tg)
        self.action_map = action_map
        config = policy.config
        self.start = config.n_obs_steps - 1 if start is None else int(start)
        horizon = int(cpm.config["horizon"])
        if self.start + horizon > config.horizon:
            raise ValueError(
                f"the CPM's {horizon} steps from step {self.start} do not fit the policy's chunk of {config.horizon}"
            )
        self._batch: Optional[Dict[str, torch.Tensor]] = None
        self._feasibility: Optional[FeasibilityGradient] = None
        self._timesteps: Sequence[int] = ()

    @property
    def config(self):
        return self.policy.config

    def reset(self) -> None:
        self.policy.reset()

    @torch.no_grad()
    def select_action(self, batch: Dict[str, torch.Tensor], noise: Optional[torch.Tensor] = None) -> torch.Tensor:
        with self._guiding(batch):
            return self.policy.select_action(batch, noise=noise)

    @torch.no_grad()
    def predict_action_chunk(self, batch: Dict[str, torch.Tensor], noise: Optional[torch.Tensor] = None) -> torch.Tensor:
        with self._guiding(batch):
            return self.policy.predict_action_chunk(batch, noise=noise)

    @torch.no_grad()
    def sample_chunk(self, batch: Dict[str, torch.Tensor], noise: Optional[torch.Tensor] = None) -> torch.Tensor:
        """The whole denoised chunk (``horizon`` steps from ``n_obs_steps - 1`` frames back), as
        ``DiffusionModel.conditional_sample`` returns it: what the CPM scores."""
        batch = dict(batch)
        image_features = getattr(self.policy.config, "image_features", None)
        if image_features:
            # As predict_action_chunk stacks a batch's cameras (lerobot 0.6.1).
            for key in image_features:
                if batch[key].ndim == 4:
                    batch[key] = batch[key].unsqueeze(1)
            batch["observation.images"] = torch.stack([batch[key] for key in image_features], dim=-4)
        with self._guiding(batch):
            model = self.policy.diffusion
            global_cond = model._prepare_global_conditioning(batch)  # noqa: SLF001 (lerobot's own)
            return model.conditional_sample(global_cond.shape[0], global_cond=global_cond, noise=noise)

    def feasibility(self, batch: Dict[str, torch.Tensor]) -> FeasibilityGradient:
        """The score and its gradient for chunks under ``batch``'s observation."""
        return FeasibilityGradient(self.cpm, self.observation_fn(batch), self.start, self.action_map)

    @contextlib.contextmanager
    def _guiding(self, batch: Dict[str, torch.Tensor]) -> Iterator[None]:
        model = self.policy.diffusion
        scheduler = model.noise_scheduler
        scheduler.set_timesteps(model.num_inference_steps)
        timesteps = [int(t) for t in scheduler.timesteps]
        # Alg. 1: for k = K, ..., 1, guided where k <= K_TouchGuide: the last k_tg of the loop.
        self._timesteps = set(timesteps[len(timesteps) - min(self.k_tg, len(timesteps)) :]) if self.k_tg else set()
        self._batch, self._feasibility = batch, None
        unet = model.unet
        model.unet = _GuidedUnet(unet, scheduler, self)
        try:
            yield
        finally:
            model.unet = unet
            self._batch, self._feasibility = None, None

    def _guided(self, t: int) -> bool:
        return t in self._timesteps

    def _gradient(self) -> FeasibilityGradient:
        if self._feasibility is None:
            self._feasibility = self.feasibility(self._batch)
        return self._feasibility


def guided_euler_integrate(
    denoise_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    noise: torch.Tensor,
    num_steps: int,
    gradient: Optional[Callable[[torch.Tensor], torch.Tensor]],
    eta: float,
    k_tg: int,
    **euler_kwargs: Any,
) -> torch.Tensor:
    """lerobot's ``euler_integrate`` (pi0/pi0.5's sampling loop) with TouchGuide's velocity
    correction on the last ``k_tg`` of ``num_steps`` steps (``time <= k_tg / num_steps``),
    never at ``time = 1``. ``gradient(x_t)`` is ``grad_A s`` (a ``FeasibilityGradient``)."""
    from lerobot.policies.common.flow_matching import euler_integrate

    if eta < 0 or k_tg < 0 or num_steps < 1:
        raise ValueError(f"eta {eta}, k_tg {k_tg}, num_steps {num_steps}")

    def guided(x_t: torch.Tensor, time: torch.Tensor) -> torch.Tensor:
        v = denoise_fn(x_t, time)
        t = float(time.reshape(-1)[0])
        # Whole steps, as touchline_train::guided_steps counts them.
        if gradient is None or k_tg == 0 or t >= 1.0 or round(t * num_steps) > k_tg:
            return v
        return v - eta * (t / (1.0 - t)) * gradient(x_t)

    return euler_integrate(guided, noise, num_steps, **euler_kwargs)
