"""The task-level check of TouchGuide (tests/cpm_torch.rs): contact that only one of two
visually identical motions makes.

    python contact_choice.py dataset OUT_DIR EPISODES SEED
        A LeRobot v3.0 dataset written by lerobot's own `LeRobotDataset.create`: a TacUMI
        gripper (robot_type xense_flare, the fork's state names) holds still for four frames,
        then moves 0.2 m along +y or along -y, half the episodes each way. The wrist camera
        sees the same grey image in every frame of every episode; only the left tactile
        sensor's force field tells the two apart: the object is pressed against the half of
        the pad that faces the way the gripper goes (1 N normal force on taxel columns 0-9 for
        +y, 10-19 for -y, noise elsewhere). The action is the next frame's state.

    python contact_choice.py evaluate EXPORTED_DATASET HELD_OUT_DATASET CPM_EXPORT REPORT.json
        Trains a small lerobot Diffusion Policy (images and state, no touch) for a few hundred
        steps on the exported demonstrations, then on every held-out episode predicts the
        chunk at frame 3 (both observation steps still, so the policy cannot know the side)
        with and without TouchGuide (the CPM sees the force field), the same noise for both,
        and reports each chunk's mean distance in y to the recorded (feasible) motion.
"""
import json
import pathlib
import sys

import numpy as np

FPS = 10
LENGTH = 24
STILL = 4
STEP_M = 0.01
NAMES = ["tcp.x", "tcp.y", "tcp.z", "tcp.r1", "tcp.r2", "tcp.r3", "tcp.r4", "tcp.r5", "tcp.r6", "gripper.pos"]
IMAGE = (32, 32)


def side_of(episode: int, seed: int) -> int:
    """+1 or -1, balanced: episode pairs take both sides in a seeded order."""
    rng = np.random.default_rng(seed * 1000 + episode // 2)
    first = 1 if rng.random() < 0.5 else -1
    return first if episode % 2 == 0 else -first


def state(side: int, k: int) -> list:
    y = side * STEP_M * max(k - STILL + 1, 0)
    return [0.30, y, 0.20, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.5]


def force_field(side: int, rng: np.random.Generator) -> np.ndarray:
    field = (0.02 * rng.standard_normal((35, 20, 3))).astype(np.float32)
    columns = slice(0, 10) if side > 0 else slice(10, 20)
    field[:, columns, 2] += 1.0
    return field


def write_dataset(out: pathlib.Path, episodes: int, seed: int) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.images.wrist_cam": {"dtype": "image", "shape": [IMAGE[0], IMAGE[1], 3],
                                         "names": ["height", "width", "channels"]},
        "observation.force.left": {"dtype": "float32", "shape": [35, 20, 3], "names": None},
        "observation.state": {"dtype": "float32", "shape": [10], "names": NAMES},
        "action": {"dtype": "float32", "shape": [10], "names": NAMES},
    }
    dataset = LeRobotDataset.create("touchline/contact_choice", FPS, features, root=out, robot_type="xense_flare",
                                    use_videos=False)
    grey = np.full((IMAGE[0], IMAGE[1], 3), 128, dtype=np.uint8)
    rng = np.random.default_rng(seed)
    for e in range(episodes):
        side = side_of(e, seed)
        for k in range(LENGTH):
            dataset.add_frame({
                "observation.images.wrist_cam": grey,
                "observation.force.left": force_field(side, rng),
                "observation.state": np.asarray(state(side, k), dtype=np.float32),
                "action": np.asarray(state(side, k + 1), dtype=np.float32),
                "task": "reach the object",
            })
        dataset.save_episode()
    dataset.finalize()


HORIZON = 16
N_OBS = 2
AT_FRAME = STILL - 1  # the last frame before the move: both observation steps are still
DRAWS = 8


def evaluate(exported: pathlib.Path, held_out: pathlib.Path, cpm_export: pathlib.Path, report_path: pathlib.Path,
             train_steps: int = 400) -> None:
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from touchline_client.cpm import Cpm
    from touchline_client.lerobot_eval import (chunk_scores, cpm_observation, delta_timestamps, guided_chunks,
                                               small_diffusion_policy, train_briefly)

    torch.manual_seed(0)
    keys = ["observation.images.wrist_cam", "observation.state", "action"]
    train = LeRobotDataset("touchline/contact_choice", root=exported,
                           delta_timestamps=delta_timestamps(keys, FPS, N_OBS, HORIZON))
    # The policy sees the camera and the gripper's state, not touch.
    policy, pre, post, inputs = small_diffusion_policy(train.meta, N_OBS, HORIZON)
    losses = train_briefly(policy, pre, train, train_steps)
    cpm = Cpm.from_export(cpm_export).eval()
    test = LeRobotDataset("touchline/contact_choice", root=held_out,
                          delta_timestamps=delta_timestamps(keys + ["observation.force.left"], FPS, N_OBS, HORIZON))
    report = {"train_steps": train_steps, "first_loss": losses[0], "last_loss": sum(losses[-20:]) / 20,
              "episodes": [], "draws": DRAWS}
    for episode in range(test.meta.total_episodes):
        start = int(test.meta.episodes[episode]["dataset_from_index"])
        item = test[start + AT_FRAME]
        # The CPM's observation from the held-out frames as touchline would serve them.
        o = cpm_observation(cpm, item)
        chunks = guided_chunks(policy, pre, post, cpm, o, item, inputs, SETTINGS, draws=DRAWS, seed=episode)
        recorded = item["action"]
        y_recorded = recorded[:, 1]
        # Does the CPM tell the sides apart? The recorded chunk against its mirror in y.
        mirrored = recorded.clone()
        mirrored[:, 1] = -mirrored[:, 1]
        pair = chunk_scores(cpm, o, torch.stack([recorded, mirrored]), pre, item, inputs, N_OBS - 1)
        row = {"episode": episode, "side": 1 if float(y_recorded[-1]) > 0 else -1,
               "cpm_prefers_recorded": float(pair[0] > pair[1]), "cpm_margin": float(pair[0] - pair[1])}
        for name, (chunk, score) in chunks.items():
            row[f"{name}_distance_m"] = float((chunk[:, :, 1] - y_recorded).abs().mean())
            row[f"{name}_right_side"] = float((torch.sign(chunk[:, -1, 1]) == row["side"]).float().mean())
            row[f"{name}_score"] = score
        report["episodes"].append(row)
    rows = report["episodes"]
    report["cpm_prefers_recorded"] = sum(r["cpm_prefers_recorded"] for r in rows) / len(rows)
    report["cpm_margin"] = sum(r["cpm_margin"] for r in rows) / len(rows)
    for name, _, _ in SETTINGS:
        report[f"{name}_distance_m"] = sum(r[f"{name}_distance_m"] for r in rows) / len(rows)
        report[f"{name}_right_side"] = sum(r[f"{name}_right_side"] for r in rows) / len(rows)
        report[f"{name}_score"] = sum(r[f"{name}_score"] for r in rows) / len(rows)
    report_path.write_text(json.dumps(report, indent=2))
    print(json.dumps({k: v for k, v in report.items() if k != "episodes"}))


import os

# The guidance the test asserts on: the last half of the 10 DDIM steps (late steps refine a
# chunk; guiding from the first, where alpha_bar is small and the scheduler clips the chunk,
# overshoots: eta 30 on all 10 steps lands farther than unguided). CC_ETA / CC_KTG override,
# CC_SWEEP="eta:k,..." reports more settings beside it.
ETA = float(os.environ.get("CC_ETA", "30.0"))
K_TG = int(os.environ.get("CC_KTG", "5"))
#: (name, eta, k_tg): the unguided policy, the guided one the test asserts on, and more.
SETTINGS = [("unguided", 0.0, 0), ("guided", ETA, K_TG)] + [
    (f"eta{e}_k{k}", float(e), int(k))
    for e, k in (pair.split(":") for pair in os.environ.get("CC_SWEEP", "").split(",") if pair)
]


if __name__ == "__main__":
    if sys.argv[1] == "dataset":
        write_dataset(pathlib.Path(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]))
    elif sys.argv[1] == "evaluate":
        evaluate(*(pathlib.Path(p) for p in sys.argv[2:6]))
    else:
        raise SystemExit(__doc__)
