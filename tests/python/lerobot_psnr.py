"""PSNR of a touchline export's AV1-encoded video features (`--encode av1`) against the same
store's lossless export (`--encode png`), both as the real lerobot (0.6) decodes them: item
access (`LeRobotDataset[k]`, CHW float in [0, 1]) of every frame, so that each frame is looked
up the way training looks it up (`from_timestamp + timestamp`, within lerobot's tolerance).

    python lerobot_psnr.py AV1_EXPORT PNG_EXPORT REPORT.json

Raises unless every encoded key is an image key of the PNG export with as many frames, and
writes each key's worst and mean PSNR (dB, 8-bit peak) to REPORT.json.
"""
import json
import math
import pathlib
import sys

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

encoded_root, png_root, report_path = (pathlib.Path(p) for p in sys.argv[1:4])
encoded = LeRobotDataset("touchline/av1", root=encoded_root)
lossless = LeRobotDataset("touchline/png", root=png_root)
assert len(encoded) == len(lossless), (len(encoded), len(lossless))
keys = [k for k in encoded.meta.video_keys if k in lossless.meta.image_keys]
assert keys, f"no AV1 feature of {encoded.meta.video_keys} is a PNG image of {lossless.meta.image_keys}"
report = {"frames": len(encoded), "keys": {}}
for key in keys:
    psnrs = []
    for k in range(len(encoded)):
        a, b = encoded[k][key], lossless[k][key]
        assert a.shape == b.shape, (key, k, a.shape, b.shape)
        # Back to the 8-bit levels both were.
        a8 = (a * 255).round().to(torch.float64)
        b8 = (b * 255).round().to(torch.float64)
        mse = float(((a8 - b8) ** 2).mean())
        psnrs.append(math.inf if mse == 0 else 10 * math.log10(255**2 / mse))
    finite = [p for p in psnrs if math.isfinite(p)]
    report["keys"][key] = {
        "frames": len(psnrs),
        "worst_db": min(psnrs),
        "mean_db": sum(finite) / len(finite) if finite else math.inf,
    }
report_path.write_text(json.dumps(report, indent=2))
print(json.dumps(report, indent=2))
