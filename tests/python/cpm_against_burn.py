"""The PyTorch CPM (touchline_client.cpm) against burn's, on the same weights and inputs.

    python cpm_against_burn.py EXPORT_DIR INPUTS.safetensors REPORT.json

EXPORT_DIR is a `touchline export cpm` folder (tests/cpm_torch.rs writes one per model
configuration); INPUTS holds the observation (`stream.K`, `images`, `embeddings`, `force`),
the action chunks (`actions`) and what burn computed: each chunk's score (`expected.scores`)
and the hand-written gradient of the score with respect to the chunk (`expected.gradient`).
Writes the largest absolute differences to REPORT.json; the Rust test bounds them.
"""
import json
import pathlib
import sys

import torch
from safetensors.torch import load_file

from touchline_client.cpm import Cpm

export, inputs_path, report_path = (pathlib.Path(p) for p in sys.argv[1:4])
torch.set_default_dtype(torch.float32)
cpm = Cpm.from_export(export).eval()
inputs = load_file(str(inputs_path))
streams = []
k = 0
while f"stream.{k}" in inputs:
    streams.append(inputs[f"stream.{k}"])
    k += 1
actions = inputs["actions"].clone().requires_grad_(True)
observation = cpm.observe(
    streams=streams,
    force=inputs.get("force"),
    images=inputs.get("images"),
    embeddings=inputs.get("embeddings"),
    batch=actions.shape[0],
)
scores = cpm.score_chunks(observation, actions)
# Each chunk's score depends on that chunk alone: the gradient of the sum is each one's.
(gradient,) = torch.autograd.grad(scores.sum(), actions)
expected_scores = inputs["expected.scores"]
expected_gradient = inputs["expected.gradient"].reshape(gradient.shape)
report = {
    "chunks": int(actions.shape[0]),
    # Parameters and batch-norm running statistics (burn counts both), not the update counts.
    "parameters": sum(t.numel() for k, t in cpm.state_dict().items() if not k.endswith("num_batches_tracked")),
    "max_score_diff": float((scores.detach() - expected_scores).abs().max()),
    "max_gradient_diff": float((gradient - expected_gradient).abs().max()),
    "max_gradient": float(expected_gradient.abs().max()),
    "scores": scores.detach().tolist(),
}
report_path.write_text(json.dumps(report, indent=2))
print(json.dumps(report))
