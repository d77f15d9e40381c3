"""Checks a touchline LeRobot export with the real lerobot (0.6): `LeRobotDataset` opens it,
a DataLoader with a 16-step action chunk (`delta_timestamps`) iterates it, the state and
action equal the source dataset's bit for bit, image features decode to the expected
pixels, and meta/stats.json agrees with lerobot's own `compute_episode_stats` +
`aggregate_stats` over the exported data.

    python lerobot_export.py EXPORT SOURCE_DATASET REPORT.json

SOURCE_DATASET is the LeRobot dataset that was ingested (its parquet is read with pyarrow), or
`-` for an export of another format's episodes (nothing to compare bit for bit).
The checks write what they compared to REPORT.json; any failed check raises.
"""
import json
import pathlib
import sys

import numpy as np
import pyarrow.parquet as pq
import torch
from PIL import Image
import io

from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats

export, source, report_path = (pathlib.Path(p) for p in sys.argv[1:4])
# How far (in 8-bit levels) a video feature's statistics may be from lerobot's (see below).
VIDEO_LEVELS = 4.0
has_source = sys.argv[2] != "-"
report = {}

ds = LeRobotDataset("touchline/export", root=export)
fps = ds.meta.fps
chunk = [k / fps for k in range(16)]
ds_chunked = LeRobotDataset("touchline/export", root=export, delta_timestamps={"action": chunk})
report["episodes"] = ds.meta.total_episodes
report["frames"] = len(ds)
loader = torch.utils.data.DataLoader(ds_chunked, batch_size=8, shuffle=False, num_workers=0)
batch = next(iter(loader))
report["action_chunk_shape"] = list(batch["action"].shape)
report["state_shape"] = list(batch["observation.state"].shape)
assert batch["action"].shape == (8, 16, ds.meta.shapes["action"][0]), batch["action"].shape
assert batch["action_is_pad"].shape == (8, 16)

# State and action against the source, frame by frame, bit for bit.
src_files = sorted((source / "data").rglob("*.parquet")) if has_source else []
src = {}
for f in src_files:
    t = pq.read_table(f)
    for key in ("observation.state", "action"):
        src.setdefault(key, []).extend(t.column(key).to_pylist())
got = ds.hf_dataset.with_format(None)
for key in ("observation.state", "action") if has_source else ():
    want = np.array(src[key], dtype=np.float32)
    have = np.array([np.asarray(v, dtype=np.float32) for v in got[key]])
    assert want.shape == have.shape, (key, want.shape, have.shape)
    assert (want.view(np.uint32) == have.view(np.uint32)).all(), f"{key} differs from the source"
    report[f"{key}_bit_exact_values"] = int(want.size)

# The image and video features decode (lerobot's own path: item access gives CHW float
# tensors in [0, 1]).
item = ds[0]
for key in ds.meta.camera_keys:
    report.setdefault("image_shapes", {})[key] = list(item[key].shape)
    assert item[key].dtype == torch.float32 and float(item[key].max()) <= 1.0

# Tactile PNGs as recorded: the exported bytes decode to the source's pixels.
for f in src_files:
    t = pq.read_table(f)
    for key in ds.meta.image_keys:
        if key not in t.column_names:
            continue
        source_images = t.column(key).to_pylist()
        exported = got[key]
        for k, (s, e) in enumerate(zip(source_images, exported)):
            a = np.asarray(Image.open(io.BytesIO(s["bytes"])).convert("RGB"))
            b = np.asarray(e.convert("RGB"))
            assert (a == b).all(), f"{key} frame {k} differs"
        report.setdefault("images_equal_to_source", {})[key] = len(source_images)

# Video features re-muxed from the recording: every frame, as lerobot decodes it, equals the
# source's frame as lerobot decodes that (the same compressed samples).
if has_source:
    src_ds = LeRobotDataset("touchline/source", root=source)
    for key in ds.meta.video_keys:
        assert key in src_ds.meta.video_keys, f"{key} is a video in the export, not in the source"
        assert len(src_ds) == len(ds)
        for k in range(len(ds)):
            a, b = ds[k][key], src_ds[k][key]
            assert a.shape == b.shape, (key, k, a.shape, b.shape)
            assert torch.equal(a, b), f"{key} frame {k} differs from the source's (max {float((a - b).abs().max())})"
        report.setdefault("video_frames_equal_to_source", {})[key] = len(ds)
report["video_keys"] = list(ds.meta.video_keys)

# Episode extras are loaded beside lerobot's own columns.
report["touchline_episode_ids"] = list(ds.meta.episodes["touchline/episode_id"])

# meta/stats.json against lerobot's own statistics of the exported data.
per_episode = []
features = ds.meta.features
for e in range(ds.meta.total_episodes):
    lo = ds.meta.episodes["dataset_from_index"][e]
    hi = ds.meta.episodes["dataset_to_index"][e]
    rows = got.select(range(lo, hi))
    data = {}
    for key, ft in features.items():
        if ft["dtype"] in ("image", "video"):
            tmp = export / ".stats_images" / key / str(e)
            tmp.mkdir(parents=True, exist_ok=True)
            paths = []
            if ft["dtype"] == "video":
                # Decoded by lerobot, back to the 8-bit frames they were.
                frames = [ds[k][key] for k in range(lo, hi)]
                images = [Image.fromarray((f.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)) for f in frames]
            else:
                images = rows[key]
            for k, img in enumerate(images):
                p = tmp / f"{k:06d}.png"
                img.convert("RGB").save(p)
                paths.append(str(p))
            data[key] = paths
        else:
            data[key] = np.array(rows[key], dtype=np.float32 if ft["dtype"] == "float32" else None)
    per_episode.append(compute_episode_stats(data, features))
theirs = aggregate_stats(per_episode)
ours = json.loads((export / "meta/stats.json").read_text())
worst = {}
for key, stats in theirs.items():
    assert key in ours, f"stats.json lacks {key}"
    for name, value in stats.items():
        a = np.asarray(ours[key][name], dtype=np.float64)
        b = np.asarray(value, dtype=np.float64)
        assert a.shape == b.shape, (key, name, a.shape, b.shape)
        scale = np.maximum(np.abs(np.asarray(theirs[key]["max"], dtype=np.float64) - np.asarray(theirs[key]["min"], dtype=np.float64)), 1e-6)
        if name == "count":
            assert (a == b).all(), (key, name, a, b)
            continue
        # Quantiles come off lerobot's 5000-bin histogram: within two bins of the range. The
        # std: lerobot takes sqrt(E[x^2] - E[x]^2) from float32 sums, which cancel and drift
        # (a force field's 24 500 rows: 2.7e-6 of E[x^2]); ours is the same formula in
        # float64, so the variances agree to 1e-5 of E[x^2]. The rest within 1e-4 of the range.
        image = features[key]["dtype"] in ("image", "video")
        video = features[key]["dtype"] == "video"
        if video and name != "count":
            # touchline decodes a video's sampled frames itself (rav1d, its own BT.601
            # conversion); lerobot decodes through FFmpeg (torchcodec or PyAV), whose YUV to RGB
            # conversion rounds differently: values within a few levels of 255.
            err = float(np.max(np.abs(a - b))) if a.size else 0.0
            if name == "std":
                err = float(np.max(np.abs(a - b)))
            tol = VIDEO_LEVELS / 255.0
        elif image and name == "mean":
            # lerobot sums an image's pixels (about 10^6 per channel here) in float32 along a
            # strided axis, without pairwise summation: its means drift by up to a few 1e-3
            # of the value (seen: 3.1e-3). Ours are float64 sums of the same samples.
            err = float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-6)))
            tol = 1e-2
        elif name == "std":
            mean = np.asarray(theirs[key]["mean"], dtype=np.float64)
            err = float(np.max(np.abs(a**2 - b**2) / np.maximum(mean**2 + b**2, 1e-12))) if a.size else 0.0
            # Images: the same drift on 10^6 values a channel (a near-constant channel's std
            # comes out 0.044 from lerobot where it is 0.0027: 1.3e-2 of E[x^2]).
            tol = 2e-2 if image else 1e-5
        else:
            tol = 2.0 / 5000 if name.startswith("q") else 1e-4
            err = float(np.max(np.abs(a - b) / np.broadcast_to(scale, a.shape))) if a.size else 0.0
        worst[f"{key}/{name}"] = err
        assert err <= tol, f"{key} {name}: ours {a.ravel()[:4]} lerobot {b.ravel()[:4]} (relative to range {err:.2e} > {tol})"
report["stats_worst_relative_error"] = max(worst.values())
report["stats_compared"] = len(worst)
report["stats_worst"] = worst
import shutil
shutil.rmtree(export / ".stats_images", ignore_errors=True)
report_path.write_text(json.dumps(report, indent=2))
print(json.dumps(report, indent=2))
