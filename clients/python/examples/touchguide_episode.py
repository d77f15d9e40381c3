"""A lerobot Diffusion Policy over one episode of a LeRobot dataset, guided by a touchline CPM
and not, printing the CPM's score of each predicted chunk both ways.

    python touchguide_episode.py --dataset EXPORTED_DATASET --cpm CPM_EXPORT --episode 3 \\
        [--train-steps 400] [--eta 30] [--k-tg 5] [--draws 4] [--encoder wrist_cam=dinov2-small/]

The dataset is one `touchline export lerobot` wrote (or any LeRobot v3.0 dataset whose
streams and force sensors the CPM reads); the CPM an export of a checkpoint trained in the
policy's normalised action space (`[policy_normalizer]` with the dataset's `meta/stats.json`,
MIN_MAX, `action_space = "ee_absolute"`, so that guidance needs no action map). The policy is
a small Diffusion Policy over the dataset's cameras and state, random or trained for
`--train-steps` on every other episode; along the held-out episode it predicts a chunk every
`n_action_steps` frames from the same noise with and without guidance. Each line of output is
one chunk (JSON); the last the means.
"""
import argparse
import json
import pathlib

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from touchline_client.cpm import Cpm
from touchline_client.encoders import FrozenEncoders
from touchline_client.lerobot_eval import cpm_observation, delta_timestamps, guided_chunks, small_diffusion_policy, train_briefly


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", type=pathlib.Path, required=True)
    parser.add_argument("--cpm", type=pathlib.Path, required=True)
    parser.add_argument("--episode", type=int, required=True, help="the held-out episode (left out of training)")
    parser.add_argument("--train-steps", type=int, default=400)
    parser.add_argument("--eta", type=float, default=30.0)
    parser.add_argument("--k-tg", type=int, default=5, help="guided denoising steps, the last of the loop")
    parser.add_argument("--draws", type=int, default=4, help="chunks per observation")
    parser.add_argument("--horizon", type=int, default=16)
    parser.add_argument("--n-obs", type=int, default=2)
    parser.add_argument("--encoder", action="append", default=[], metavar="STREAM=PATH",
                        help="a frozen encoder's weights, for a CPM trained on embeddings")
    args = parser.parse_args()

    torch.manual_seed(0)
    cpm = Cpm.from_export(args.cpm).eval()
    encoders = None
    if args.encoder:
        encoders = FrozenEncoders.from_export(args.cpm, dict(e.split("=", 1) for e in args.encoder))
    meta = LeRobotDataset("local/dataset", root=args.dataset).meta
    keys = [k for k in meta.features if k.startswith(("observation.images.", "observation.state", "observation.force."))]
    fps = meta.fps
    dataset = LeRobotDataset("local/dataset", root=args.dataset,
                             delta_timestamps=delta_timestamps(keys + ["action"], fps, args.n_obs, args.horizon))
    policy, pre, post, inputs = small_diffusion_policy(dataset.meta, args.n_obs, args.horizon)
    losses = train_briefly(policy, pre, dataset, args.train_steps, skip_episodes=[args.episode]) if args.train_steps else []
    episode = dataset.meta.episodes[args.episode]
    first, last = int(episode["dataset_from_index"]), int(episode["dataset_to_index"])
    settings = [("unguided", 0.0, 0), ("guided", args.eta, args.k_tg)]
    rows = []
    for index in range(first + args.n_obs - 1, last, policy.config.n_action_steps):
        item = dataset[index]
        o = cpm_observation(cpm, item, encoders)
        chunks = guided_chunks(policy, pre, post, cpm, o, item, inputs, settings, draws=args.draws, seed=index)
        recorded = item["action"]
        row = {"frame": index - first}
        for name, (chunk, score) in chunks.items():
            row[f"{name}_score"] = round(score, 4)
            row[f"{name}_distance"] = round(float((chunk - recorded).abs().mean()), 5)
        rows.append(row)
        print(json.dumps(row), flush=True)
    summary = {"episode": args.episode, "chunks": len(rows), "train_steps": args.train_steps,
               "last_loss": sum(losses[-20:]) / max(len(losses[-20:]), 1) if losses else None}
    for key in rows[0] if rows else []:
        if key != "frame":
            summary[f"mean_{key}"] = sum(r[key] for r in rows) / len(rows)
    print(json.dumps(summary), flush=True)


if __name__ == "__main__":
    main()
