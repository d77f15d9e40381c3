"""A touchline CPM trained a few steps in PyTorch and saved back as an export.

    python cpm_train_roundtrip.py EXPORT_DIR INPUTS.safetensors OUT_EXPORT_DIR REPORT.json

Loads the export, checks touchline's loss (`info_nce`) on INPUTS against burn's
(`expected.loss`), takes three AdamW steps on that batch (the temperature clamped after each,
as touchline's trainer does), writes the model with `Cpm.save_export` to OUT_EXPORT_DIR and
its scores of INPUTS' chunks after training to REPORT.json (tests/cpm_torch.rs imports the
folder with `touchline_train::import_cpm` and compares).
"""
import json
import pathlib
import sys

import torch
from safetensors.torch import load_file

from touchline_client.cpm import Cpm, info_nce

export, inputs_path, out, report_path = (pathlib.Path(p) for p in sys.argv[1:5])
cpm = Cpm.from_export(export)
inputs = load_file(str(inputs_path))
streams = [inputs[f"stream.{k}"] for k in range(len(cpm.encoders))]
observation = dict(streams=streams, force=inputs.get("force"), batch=inputs["actions"].shape[0])
actions = inputs["actions"]
loss, _ = info_nce(cpm.observe(**observation), cpm.act(actions), cpm.logit_scale)
report = {"loss_diff": float((loss.detach() - inputs["expected.loss"]).abs().max())}
optimizer = torch.optim.AdamW(cpm.parameters(), lr=1e-3, weight_decay=0.01)
cpm.train()
for _ in range(3):
    optimizer.zero_grad()
    loss, _ = info_nce(cpm.observe(**observation), cpm.act(actions), cpm.logit_scale)
    loss.backward()
    optimizer.step()
    cpm.clamp_temperature()
cpm.eval()
with torch.no_grad():
    scores = cpm.score_chunks(cpm.observe(**observation), actions)
report["scores"] = scores.tolist()
report["loss_after"] = float(loss.detach())
cpm.save_export(out, trained_steps=3)
report_path.write_text(json.dumps(report, indent=2))
print(json.dumps(report))
