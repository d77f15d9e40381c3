"""TouchGuide on real lerobot policies (touchline_client.guidance), checked.

    python guidance_check.py CPM_EXPORT REPORT.json

CPM_EXPORT is a `touchline export cpm` folder (tests/cpm_torch.rs writes it: one stream of
6-value embeddings, two observation steps, 8 x 5 action chunks, no force, an action normaliser,
action space `ee_absolute`). The CPM reads the policy's `observation.environment_state` as its
stream, so a lerobot Diffusion Policy (random initialisation, lerobot 0.6.1's modules and
schedulers from diffusers) and the CPM see the same observation. Raises on the first failed
check; writes the figures to REPORT.json.
"""
import json
import pathlib
import sys

import torch
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.policies.common.flow_matching import euler_integrate
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.processor.normalize_processor import NormalizerProcessorStep

from touchline_client.cpm import Cpm
from touchline_client.guidance import ActionMap, FeasibilityGradient, TouchGuide, guided_euler_integrate

export, report_path = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
report = {}
cpm = Cpm.from_export(export).eval()
A, H = int(cpm.config["action_dim"]), int(cpm.config["horizon"])
B = 4


def policy(scheduler: str) -> DiffusionPolicy:
    config = DiffusionConfig(
        input_features={
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(4,)),
            "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(6,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(A,))},
        horizon=16,
        n_obs_steps=2,
        n_action_steps=8,
        down_dims=(32, 64),
        diffusion_step_embed_dim=32,
        num_train_timesteps=100,
        num_inference_steps=10,
        noise_scheduler_type=scheduler,
    )
    torch.manual_seed(1)
    return DiffusionPolicy(config).eval()


def observation_fn(batch):
    state = batch["observation.environment_state"]
    if state.ndim == 2:  # select_action's one step: the queue's two steps are the policy's
        state = state.unsqueeze(1).expand(-1, 2, -1)
    return cpm.observe(streams=[state], batch=state.shape[0])


torch.manual_seed(2)
batch = {"observation.state": torch.randn(B, 2, 4), "observation.environment_state": torch.randn(B, 2, 6)}
noise = torch.randn(B, 16, A)

# --- the action map: a raw chunk gets the same score whichever normaliser it enters by ---
raw = torch.randn(B, H, A) * 0.3 + 0.1
c_scale = torch.tensor(cpm.export["normalizer"]["scale"])
c_offset = torch.tensor(cpm.export["normalizer"]["offset"])
direct = raw * c_scale + c_offset
stats = {
    "action": {
        "min": (torch.arange(A) * -0.2 - 1.0).tolist(),
        "max": (torch.arange(A) * 0.3 + 0.5).tolist(),
        "mean": (torch.arange(A) * 0.05).tolist(),
        "std": (torch.arange(A) * 0.1 + 0.4).tolist(),
    }
}
tensor_stats = {"action": {k: torch.tensor(v) for k, v in stats["action"].items()}}
o = observation_fn(batch)
for mode in ("MIN_MAX", "MEAN_STD"):
    step = NormalizerProcessorStep(
        features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(A,))},
        norm_map={FeatureType.ACTION: NormalizationMode[mode]},
        stats=tensor_stats,
    )
    policy_chunk = step._normalize_action(raw, inverse=False)  # lerobot's own normaliser
    action_map = ActionMap.between(cpm, stats, mode)
    mapped = action_map(policy_chunk)
    score_direct = cpm.score_chunks(o, direct)
    x = policy_chunk.clone().requires_grad_(True)
    score_mapped = cpm.score_chunks(o, action_map(x))
    (grad_policy,) = torch.autograd.grad(score_mapped.sum(), x)
    y = direct.clone().requires_grad_(True)
    (grad_cpm,) = torch.autograd.grad(cpm.score_chunks(o, y).sum(), y)
    report[f"map_{mode}"] = {
        "chunk_diff": float((mapped - direct).abs().max()),
        "score_diff": float((score_mapped - score_direct).detach().abs().max()),
        "gradient_diff": float((grad_policy - action_map.scale * grad_cpm).abs().max()),
    }
    assert report[f"map_{mode}"]["chunk_diff"] < 1e-5, report
    assert report[f"map_{mode}"]["score_diff"] < 1e-6, report
    assert report[f"map_{mode}"]["gradient_diff"] < 1e-6, report
relative = Cpm.from_export(export)
relative.export = dict(cpm.export, spec=dict(cpm.export["spec"], action_space="ee_pose"))
try:
    ActionMap.between(relative, stats, "MIN_MAX")
    raise AssertionError("a relative action space must be refused")
except ValueError as e:
    assert "ee_pose" in str(e), e

def seeded(call, *args, **kwargs):
    """DDPM's steps draw their variance noise from torch's generator: the same seed for each
    run, so that runs differ only by what the run does."""
    torch.manual_seed(4)
    return call(*args, **kwargs)


# --- Diffusion Policy, DDPM and DDIM ---
for scheduler in ("DDPM", "DDIM"):
    base = policy(scheduler)
    plain = seeded(base.predict_action_chunk, dict(batch), noise=noise.clone())
    off = TouchGuide(base, cpm, observation_fn, eta=5.0, k_tg=0)
    same = seeded(off.predict_action_chunk, dict(batch), noise=noise.clone())
    assert torch.equal(plain, same), f"{scheduler}: k_tg = 0 must be the policy bit for bit"
    # The whole chunk as the loop ends it, unguided and guided on every step.
    unguided = seeded(off.sample_chunk, dict(batch), noise=noise.clone())
    feasibility = off.feasibility(dict(batch))
    figures = {"unguided_score": float(feasibility.scores(unguided).detach().mean())}
    for k_tg in (3, 10):
        on = TouchGuide(base, cpm, observation_fn, eta=5.0, k_tg=k_tg)
        guided = seeded(on.sample_chunk, dict(batch), noise=noise.clone())
        figures[f"guided_score_k{k_tg}"] = float(feasibility.scores(guided).detach().mean())
        assert not torch.equal(guided, unguided), scheduler
    # The paper's regime: the last few steps (where the chunk is nearly clean). Guiding every
    # step of an untrained policy's loop (k_tg = 10: figures only) can overshoot where
    # alpha_bar is small and the scheduler clips the predicted chunk to [-1, 1].
    assert figures["guided_score_k3"] > figures["unguided_score"], (scheduler, figures)
    # select_action: the policy's interface; k_tg = 0 gives the policy's actions step by step.
    steps = [{k: v[:, i] for k, v in batch.items()} for i in range(2)]
    runs = []
    for wrapped in (base, TouchGuide(base, cpm, observation_fn, eta=5.0, k_tg=0)):
        wrapped.reset()
        torch.manual_seed(5)
        runs.append(torch.stack([wrapped.select_action(dict(s)) for s in steps * 5]))
    assert torch.equal(runs[0], runs[1]), scheduler
    assert runs[0].shape == (10, B, A), runs[0].shape
    report[scheduler] = figures


# --- the gradient's sign on a known answer: a score linear in the chunk, s = w . A ---
class LinearScore:
    def __init__(self, w):
        self.w = w
        self.config = {"horizon": H}

    def score_chunks(self, observation, chunk):
        return (chunk * self.w).sum(dim=(1, 2))


w = torch.zeros(H, A)
w[:, 0] = 1.0  # "move along the first action value"
linear = LinearScore(w)
base = policy("DDPM")
off = TouchGuide(base, linear, lambda b: torch.zeros(B, 1), eta=1.0, k_tg=0)
on = TouchGuide(base, linear, lambda b: torch.zeros(B, 1), eta=1.0, k_tg=10)
a0 = seeded(off.sample_chunk, dict(batch), noise=noise.clone())
a1 = seeded(on.sample_chunk, dict(batch), noise=noise.clone())
start = base.config.n_obs_steps - 1
moved = (a1 - a0)[:, start : start + H]
report["linear"] = {"first_value_moved": float(moved[..., 0].mean()), "others_moved": float(moved[..., 1:].abs().mean())}
assert (moved[..., 0].mean(dim=1) > 0).all(), report["linear"]
grad = FeasibilityGradient(linear, torch.zeros(B, 1), start)(a0)
assert torch.equal(grad[:, start : start + H], w.expand(B, -1, -1)), "grad_A (w . A) = w"
assert grad[:, :start].abs().sum() == 0 and grad[:, start + H :].abs().sum() == 0


# --- pi0-style flow matching through lerobot's euler_integrate ---
class Velocity(torch.nn.Module):
    def __init__(self):
        super().__init__()
        torch.manual_seed(3)
        self.net = torch.nn.Sequential(torch.nn.Linear(H * A + 1, 64), torch.nn.GELU(), torch.nn.Linear(64, H * A))

    def forward(self, x, t):
        flat = torch.cat([x.flatten(1), t.reshape(-1, 1).to(x.dtype)], dim=1)
        return self.net(flat).reshape(x.shape)


velocity = Velocity().eval()
flow_noise = torch.randn(B, H, A)
with torch.no_grad():
    own = euler_integrate(velocity, flow_noise.clone(), 10)
    plain = guided_euler_integrate(velocity, flow_noise.clone(), 10, None, eta=1.0, k_tg=0)
    assert torch.equal(own, plain), "k_tg = 0 must be lerobot's euler_integrate bit for bit"
    flow = {"unguided_score": float(cpm.score_chunks(o, own).mean())}
    for k_tg in (3, 10):
        gradient = FeasibilityGradient(cpm, o, 0)
        guided = guided_euler_integrate(velocity, flow_noise.clone(), 10, gradient, eta=0.5, k_tg=k_tg)
        flow[f"guided_score_k{k_tg}"] = float(cpm.score_chunks(o, guided).mean())
        # The last k_tg steps, never the one at t = 1.
        flow[f"gradient_calls_k{k_tg}"] = gradient.calls
    assert flow["gradient_calls_k3"] == 3 and flow["gradient_calls_k10"] == 9, flow
    assert flow["guided_score_k3"] > flow["unguided_score"], flow
report["flow"] = flow

report_path.write_text(json.dumps(report, indent=2))
print(json.dumps(report))
