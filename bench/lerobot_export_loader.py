#!/usr/bin/env python3
"""lerobot's DataLoader over a touchline export against the same over the dataset it came from,
on the same machine in the same run (issue 28's check that an export loses nothing in speed).

Both datasets are opened with the real `lerobot` (0.6) `LeRobotDataset`, a 16-step action chunk
through `delta_timestamps`, and iterated by `torch.utils.data.DataLoader` (batch 32, shuffled
with the same seed, `--workers` processes); the two alternate `--rounds` times so that a
slower moment of the machine hits both. Prints samples/s of each round and the medians.

    ~/lerobot-venv/bin/python bench/lerobot_tacumi.py --out /tmp/tacumi-20s --episodes 1 --seconds 20
    touchline --store /tmp/s store init && touchline --store /tmp/s ingest /tmp/tacumi-20s
    touchline --store /tmp/s export lerobot --out /tmp/tacumi-20s-export
    ~/lerobot-venv/bin/python bench/lerobot_export_loader.py /tmp/tacumi-20s /tmp/tacumi-20s-export
"""
import argparse
import json
import pathlib
import statistics
import time


def rate(root, batches, workers, seed):
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    info = json.loads((pathlib.Path(root) / "meta/info.json").read_text())
    fps = info["fps"]
    dataset = LeRobotDataset("bench/" + pathlib.Path(root).name, root=root,
                             delta_timestamps={"action": [k / fps for k in range(16)]})
    generator = torch.Generator().manual_seed(seed)
    loader = torch.utils.data.DataLoader(dataset, batch_size=32, shuffle=True, num_workers=workers,
                                         generator=generator, persistent_workers=False)
    it = iter(loader)
    next(it)  # workers started, first decoders opened
    started = time.perf_counter()
    samples = 0
    for _ in range(batches):
        batch = next(it, None)
        if batch is None:
            break
        samples += batch["action"].shape[0]
    return samples / (time.perf_counter() - started)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("source")
    parser.add_argument("export")
    parser.add_argument("--batches", type=int, default=12)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    rates = {"source": [], "export": []}
    for r in range(args.rounds):
        for name, root in (("source", args.source), ("export", args.export)):
            rates[name].append(rate(root, args.batches, args.workers, seed=r))
            print(f"round {r}: {name} {rates[name][-1]:.1f} samples/s", flush=True)
    source, export = statistics.median(rates["source"]), statistics.median(rates["export"])
    print(f"median: source {source:.1f} samples/s, export {export:.1f} samples/s, "
          f"export/source {export / source:.2f}")


if __name__ == "__main__":
    main()
