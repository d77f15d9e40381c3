#!/usr/bin/env python3
"""Writes a TacUMI-shaped LeRobotDataset v3.0 with the real `lerobot` library (0.6), as the
TouchGuide fork's `lerobot-record --robot.type=xense_flare` does: three AV1 video streams
(LeRobot's default encoder: libsvtav1, yuv420p, g=2, crf=30), two 35 x 20 x 3 force fields,
and observation.state / action with the fork's names [tcp.x .. tcp.r6, gripper.pos]
(rot6d = first two COLUMNS of R; `tcp.*` is the end effector in the robot base frame).

Frame content is synthetic but moves (a gradient and a disc that travel with the pose) so the
codec does real work. Values are analytic so tests can check them: for frame k at t = k / fps
of episode e, position (0.3 + 0.05 t, 0.1 + 0.01 e, 0.25), yaw 0.2 t, gripper.pos 0.06 + 0.01 sin t
(normalised to [0, 1] as the fork's xense_flare.py records it),
force[i] = 0.001 i + 0.01 k.

Needs lerobot in a venv of Python 3.12 (lerobot 0.6 requires it):
    $(pyenv root)/versions/3.12.*/bin/python -m venv ~/lerobot-venv
    ~/lerobot-venv/bin/pip install "lerobot[dataset]"
Then, e.g. the benchmark recording (20 s, 480 x 640 wrist, 350 x 200 tactile; keep it outside
the clone):
    ~/lerobot-venv/bin/python bench/lerobot_tacumi.py --out /tmp/tacumi-20s --episodes 1 --seconds 20
and the small test fixture committed in ingest/tests/fixtures/lerobot_real:
    ~/lerobot-venv/bin/python bench/lerobot_tacumi.py --out ingest/tests/fixtures/lerobot_real \
        --episodes 2 --frames 12 --wrist 48x64 --tactile 70x40
"""
import argparse
import math
import pathlib
import shutil

import numpy as np

NAMES = ["tcp.x", "tcp.y", "tcp.z", "tcp.r1", "tcp.r2", "tcp.r3", "tcp.r4", "tcp.r5", "tcp.r6", "gripper.pos"]


def size(text):
    h, w = text.split("x")
    return int(h), int(w)


def state(e, k, fps):
    t = k / fps
    yaw = 0.2 * t
    c, s = math.cos(yaw), math.sin(yaw)
    r = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    rot6d = list(r[:, 0]) + list(r[:, 1])  # first two columns, as the fork writes them
    return np.array([0.3 + 0.05 * t, 0.1 + 0.01 * e, 0.25] + rot6d + [0.06 + 0.01 * math.sin(t)], dtype=np.float32)


def picture(h, w, e, k, phase):
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    cx = w * (0.3 + 0.4 * (0.5 + 0.5 * math.sin(0.1 * k + phase)))
    cy = h * (0.5 + 0.2 * math.cos(0.07 * k + phase))
    disc = ((xx - cx) ** 2 + (yy - cy) ** 2) < (0.15 * min(h, w)) ** 2
    img = np.empty((h, w, 3), dtype=np.uint8)
    img[..., 0] = (xx / w * 200 + 8 * k) % 256
    img[..., 1] = (yy / h * 160 + 60 * e) % 256
    img[..., 2] = 100
    img[disc] = (230, 200, 40)
    return img


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, type=pathlib.Path)
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--frames", type=int, default=None, help="frames per episode (overrides --seconds)")
    p.add_argument("--fps", type=int, default=30)
    p.add_argument("--wrist", type=size, default=(480, 640), help="H x W")
    p.add_argument("--tactile", type=size, default=(350, 200), help="H x W (Xense rectified output)")
    args = p.parse_args()

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    frames = args.frames if args.frames is not None else int(round(args.seconds * args.fps))
    video = lambda hw: {"dtype": "video", "shape": (hw[0], hw[1], 3), "names": ["height", "width", "channels"]}
    vector = {"dtype": "float32", "shape": (10,), "names": NAMES}
    force = {"dtype": "float32", "shape": (35, 20, 3), "names": None}
    features = {
        "observation.images.wrist_cam": video(args.wrist),
        "observation.images.left_tactile": video(args.tactile),
        "observation.images.right_tactile": video(args.tactile),
        "observation.force.left": force,
        "observation.force.right": force,
        "observation.state": vector,
        "action": vector,
    }
    if args.out.exists():
        shutil.rmtree(args.out)
    dataset = LeRobotDataset.create(
        repo_id="touchline/tacumi_lerobot",
        fps=args.fps,
        features=features,
        root=args.out,
        robot_type="xense_flare",
        use_videos=True,
    )
    tasks = ["lock opening", "chip handover"]
    grid = (0.001 * np.arange(2100, dtype=np.float32)).reshape(35, 20, 3)
    for e in range(args.episodes):
        states = [state(e, k, args.fps) for k in range(frames)]
        for k in range(frames):
            dataset.add_frame(
                {
                    "observation.images.wrist_cam": picture(*args.wrist, e, k, 0.0),
                    "observation.images.left_tactile": picture(*args.tactile, e, k, 1.0),
                    "observation.images.right_tactile": picture(*args.tactile, e, k, 2.0),
                    "observation.force.left": grid + np.float32(0.01 * k),
                    "observation.force.right": -grid - np.float32(0.01 * k),
                    "observation.state": states[k],
                    "action": states[min(k + 1, frames - 1)],
                    "task": tasks[e % len(tasks)],
                }
            )
        dataset.save_episode()
    dataset.finalize()
    print(f"wrote {args.episodes} episodes x {frames} frames to {args.out}")


if __name__ == "__main__":
    main()
