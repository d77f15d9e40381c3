#!/usr/bin/env python3
"""Writes a dual-arm dataset as the TouchGuide fork's `lerobot-record --robot.type=bi_arx5`
does, with the real `lerobot` library (0.6): joint space only. observation.state and action
hold 14 values named `left_joint_1.pos .. left_joint_6.pos, left_gripper.pos, right_joint_1.pos
.. right_gripper.pos` (robots/bi_arx5/bi_arx5.py `_motors_ft` in joint mode: radians, and the
ARX5 SDK's gripper position in metres), and one camera per arm. No end-effector pose.

Values are analytic so tests can check them: frame k at t = k / fps of episode e, joint j
(1..6) of arm a (0 left, 1 right) = 0.1 j + 0.05 a + 0.2 sin(t + 0.3 j) + 0.01 e, gripper
0.02 + 0.01 a + 0.005 sin(2 t) m; action[k] = state[k + 1] (manual-demonstration shifting).

Needs lerobot in a venv of Python 3.12 (see bench/lerobot_tacumi.py). The committed fixture:
    ~/lerobot-venv/bin/python bench/lerobot_bi_arx5.py --out ingest/tests/fixtures/lerobot_bi_arx5
"""
import argparse
import math
import pathlib
import shutil

import numpy as np

NAMES = [f"{side}_{j}.pos" for side in ("left", "right") for j in [f"joint_{i}" for i in range(1, 7)] + ["gripper"]]


def state(e, k, fps):
    t = k / fps
    out = []
    for a in range(2):
        out += [0.1 * j + 0.05 * a + 0.2 * math.sin(t + 0.3 * j) + 0.01 * e for j in range(1, 7)]
        out.append(0.02 + 0.01 * a + 0.005 * math.sin(2 * t))
    return np.array(out, dtype=np.float32)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, type=pathlib.Path)
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--fps", type=int, default=30)
    args = p.parse_args()

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    vector = {"dtype": "float32", "shape": (14,), "names": NAMES}
    camera = {"dtype": "video", "shape": (48, 64, 3), "names": ["height", "width", "channels"]}
    features = {
        "observation.images.left_wrist": camera,
        "observation.images.right_wrist": camera,
        "observation.state": vector,
        "action": vector,
    }
    if args.out.exists():
        shutil.rmtree(args.out)
    dataset = LeRobotDataset.create(
        repo_id="touchline/bi_arx5_lerobot",
        fps=args.fps,
        features=features,
        root=args.out,
        robot_type="bi_arx5",
        use_videos=True,
    )
    tasks = ["chip handover", "cup stacking"]
    for e in range(args.episodes):
        states = [state(e, k, args.fps) for k in range(args.frames + 1)]
        for k in range(args.frames):
            img = np.full((48, 64, 3), (8 * k % 256, 60 * e % 256, 100), dtype=np.uint8)
            dataset.add_frame(
                {
                    "observation.images.left_wrist": img,
                    "observation.images.right_wrist": img[:, ::-1].copy(),
                    "observation.state": states[k],
                    "action": states[k + 1],
                    "task": tasks[e % len(tasks)],
                }
            )
        dataset.save_episode()
    dataset.finalize()
    print(f"wrote {args.episodes} episodes x {args.frames} frames to {args.out}")


if __name__ == "__main__":
    main()
