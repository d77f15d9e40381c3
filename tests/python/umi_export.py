"""Checks a touchline UMI export with zarr v2 (as UMI pins it) and a reader that opens it the
way UMI's `ReplayBuffer` does (below): the arrays UMI's pipeline reads, their shapes and
dtypes, episode boundaries, and the values against the replay buffer that was ingested.

    python umi_export.py EXPORT.zarr.zip SOURCE.zarr.zip REPORT.json

The reader follows the parts of diffusion_policy/common/replay_buffer.py (UMI, MIT licence,
Copyright (c) 2023 Columbia Artificial Intelligence and Robotics Lab) that a training run
uses: `copy_from_store` of a ZipStore into memory, `episode_ends`, `n_episodes`,
`get_episode_slice`. It is written here, not copied.
"""
import json
import sys

import numpy as np
import zarr
from imagecodecs.numcodecs import register_codecs

register_codecs()


class ReplayBuffer:
    """The slice of UMI's ReplayBuffer a dataset uses: a root group with `data` and `meta`."""

    def __init__(self, root):
        assert "data" in root and "meta" in root, list(root.keys())
        assert "episode_ends" in root["meta"]
        self.root = root

    @classmethod
    def copy_from_path(cls, path):
        # UMI: zarr.ZipStore(path, mode="r") copied into a MemoryStore before use.
        with zarr.ZipStore(path, mode="r") as source:
            store = zarr.MemoryStore()
            zarr.copy_store(source, store)
        return cls(zarr.group(store))

    @property
    def data(self):
        return self.root["data"]

    @property
    def episode_ends(self):
        return self.root["meta"]["episode_ends"][:]

    @property
    def n_episodes(self):
        return len(self.episode_ends)

    def get_episode_slice(self, idx):
        start = 0 if idx == 0 else int(self.episode_ends[idx - 1])
        return slice(start, int(self.episode_ends[idx]))

    def __getitem__(self, key):
        return self.data[key]


export, source, report_path = sys.argv[1:4]
rb = ReplayBuffer.copy_from_path(export)
src = ReplayBuffer.copy_from_path(source)
report = {"n_episodes": rb.n_episodes, "episode_ends": rb.episode_ends.tolist()}
assert rb.episode_ends.dtype == np.int64
assert (rb.episode_ends == src.episode_ends).all(), (rb.episode_ends, src.episode_ends)
n = int(rb.episode_ends[-1])
compared = {}
for key in sorted(src.data.keys()):
    if key not in rb.data:
        raise AssertionError(f"the export lacks data/{key}")
    a, b = rb[key][:], src[key][:]
    assert a.shape == b.shape and a.dtype == b.dtype, (key, a.shape, a.dtype, b.shape, b.dtype)
    assert a.shape[0] == n
    if "_demo_" in key:
        # Not kept at ingest (the source's are placeholders): checked against UMI's meaning below.
        continue
    if key.endswith("_rgb"):
        # The recorded JPEG XL frames, verbatim: decoded pixels equal.
        assert (a == b).all(), key
        compared[key] = "pixels equal"
    elif key.endswith("_eef_pos") or key.endswith("_gripper_width"):
        assert (a.view(np.uint32) == b.view(np.uint32)).all(), key
        compared[key] = "bit for bit"
    else:
        # Rotation vectors go through the stored quaternion: float32 rounding.
        err = float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64))))
        assert err < 1e-6, (key, err)
        compared[key] = err
# UMI's 07_generate_replay_buffer.py: demo_start_pose / demo_end_pose hold the episode's first
# and last pose (position, rotation vector) on every frame of the episode.
robots = sorted({k.split("_")[0] for k in rb.data.keys() if k.endswith("_eef_pos")})
for e in range(rb.n_episodes):
    s = rb.get_episode_slice(e)
    for r in robots:
        pose = np.concatenate([rb[f"{r}_eef_pos"][s], rb[f"{r}_eef_rot_axis_angle"][s]], axis=1)
        start, end = rb[f"{r}_demo_start_pose"][s], rb[f"{r}_demo_end_pose"][s]
        assert (start == pose[0]).all() and (end == pose[-1]).all(), (r, e)
compared["demo_start_pose/demo_end_pose"] = "first/last pose of each episode"
report["compared"] = compared
report["touchline"] = rb.root.attrs.asdict().get("touchline")
with open(report_path, "w") as f:
    json.dump(report, f, indent=2)
print(json.dumps(report, indent=2))
