"""What TouchGuide costs per action chunk on lerobot's Diffusion Policy (issue 29, P4).

    python bench/guidance_cost.py [--rounds 3] [--k-tg 20] [--threads N]

lerobot 0.6.1's default `DiffusionConfig` (ResNet18 vision backbone, U-Net down_dims
(512, 1024, 2048), DDPM, 100 inference steps, horizon 16, two observation steps) on a PushT-
sized input (one 96 x 96 camera, 2-D state and action), random weights (the cost does not
depend on them; no ImageNet backbone weights), and the `paper` CPM preset in PyTorch (touchline_client.cpm: 16 fusion blocks
of width 768, 12 heads, O_t and a_t of width 512, action encoder of 256 channels; three streams
of 384-wide frozen embeddings and two force fields, two observation steps), 118 M parameters.
Per round, in alternating order on the same observation and noise: the unguided chunk, the
chunk guided on the last K_TG steps with O_t computed in the call (the CPM's fusion
transformer over the stream tokens; the frozen encoder's own pass over the camera images,
DINOv2 on the robot, is not in it), and the same with O_t given. Prints the medians and the
ratios to the unguided call. Needs lerobot 0.6.1 with diffusers, and clients/python on the
path (PYTHONPATH=clients/python).
"""
import argparse
import statistics
import time

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

from touchline_client.cpm import Cpm
from touchline_client.guidance import FeasibilityGradient, TouchGuide

parser = argparse.ArgumentParser()
parser.add_argument("--rounds", type=int, default=3)
parser.add_argument("--k-tg", type=int, default=20)
parser.add_argument("--threads", type=int, default=0)
args = parser.parse_args()
if args.threads:
    torch.set_num_threads(args.threads)

torch.manual_seed(0)
config = DiffusionConfig(
    input_features={
        "observation.image": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 96, 96)),
        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(2,)),
    },
    output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))},
    # Random weights: the default would download torchvision's (this machine is offline).
    pretrained_backbone_weights=None,
)
policy = DiffusionPolicy(config).eval()
n_obs, horizon = config.n_obs_steps, config.horizon
sensors, width, streams = 2, 384, 3
cpm = Cpm(
    {
        "image_streams": streams,
        "n_obs": n_obs,
        "image_side": 224,
        "force_sensors": sensors,
        "use_force": True,
        "horizon": horizon - (n_obs - 1),
        "action_dim": 2,
        "d_model": 768,
        "heads": 12,
        "layers": 16,
        "mlp_ratio": 4,
        "embed_dim": 512,
        "cnn_channels": [16, 32, 64],
        "embedding_width": 0,
        "action_channels": 256,
        "init_temperature": 0.07,
        "streams": [
            {"name": f"s{k}", "input": {"kind": "embeddings", "width": width, "tokens": 1}} for k in range(streams)
        ],
    }
).eval()
cpm_inputs = {
    "streams": [torch.randn(1, n_obs, width) for _ in range(streams)],
    "force": torch.randn(1, n_obs * sensors, 35 * 20 * 3) * 0.1,
}
with torch.no_grad():
    fixed_o = cpm.observe(**cpm_inputs)
batch = {
    "observation.image": torch.randn(1, n_obs, 3, 96, 96),
    "observation.state": torch.randn(1, n_obs, 2),
}
noise = torch.randn(1, horizon, 2)
parameters = {
    "policy": sum(p.numel() for p in policy.parameters()),
    "cpm": sum(p.numel() for p in cpm.parameters()),
}
runs = {
    "unguided": TouchGuide(policy, cpm, lambda b: fixed_o, eta=1.0, k_tg=0),
    "guided, O_t in the call": TouchGuide(
        policy, cpm, lambda b: cpm.observe(**cpm_inputs), eta=1.0, k_tg=args.k_tg
    ),
    "guided, O_t given": TouchGuide(policy, cpm, lambda b: fixed_o, eta=1.0, k_tg=args.k_tg),
}
seconds = {name: [] for name in runs}
if args.rounds == 0:  # the components only, against one unguided chunk
    started = time.perf_counter()
    runs["unguided"].sample_chunk(dict(batch), noise=noise.clone())
    seconds = {"unguided": [time.perf_counter() - started]}
for round_ in range(args.rounds + 1 if args.rounds else 0):
    order = list(runs.items())
    if round_ % 2:
        order.reverse()
    for name, guide in order:
        torch.manual_seed(1)
        started = time.perf_counter()
        guide.sample_chunk(dict(batch), noise=noise.clone())
        if round_ > 0:  # the first round warms up
            seconds[name].append(time.perf_counter() - started)

# What guidance adds, timed alone: O_t once per chunk, and one gradient per guided step.
start = n_obs - 1
gradient = FeasibilityGradient(cpm, fixed_o, start)
chunk = torch.randn(1, horizon, 2)


def timed(call, n):
    call()
    started = time.perf_counter()
    for _ in range(n):
        call()
    return (time.perf_counter() - started) / n


with torch.no_grad():
    observe_s = timed(lambda: cpm.observe(**cpm_inputs), 10)
gradient_s = timed(lambda: gradient(chunk), 50)

base = statistics.median(seconds["unguided"])
print(
    f"lerobot DiffusionPolicy (default config, {parameters['policy'] / 1e6:.1f} M parameters, DDPM "
    f"{policy.diffusion.num_inference_steps} steps), paper CPM ({parameters['cpm'] / 1e6:.1f} M), "
    f"K_TG {args.k_tg}, {torch.get_num_threads()} threads, {args.rounds} rounds:"
)
for name, values in seconds.items():
    median = statistics.median(values)
    print(f"  {name}: median {median * 1e3:.0f} ms ({', '.join(f'{v * 1e3:.0f}' for v in values)}), {median / base:.4f}x")
added = observe_s + args.k_tg * gradient_s
print(
    f"  components: O_t {observe_s * 1e3:.1f} ms, one gradient {gradient_s * 1e3:.2f} ms; "
    f"K_TG {args.k_tg} gradients + O_t = {added * 1e3:.1f} ms = {(base + added) / base:.4f}x the unguided chunk "
    f"({args.k_tg} gradients alone {(base + args.k_tg * gradient_s) / base:.4f}x)"
)
