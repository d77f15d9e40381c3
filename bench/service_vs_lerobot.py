#!/usr/bin/env python3
"""touchline's batch stream against LeRobot's own loader, on the same machine and cores.

1. writes a TacUMI-like LeRobotDataset v3 with the real `lerobot` library
   (bench/lerobot_tacumi.py: AV1 videos, wrist 480 x 640 and two 350 x 200 tactile images,
   two 35 x 20 x 3 force fields, 30 fps);
2. ingests it with `touchline ingest` and serves it with `touchline serve`;
3. times `LeRobotDataset` + `torch.utils.data.DataLoader` (batch 64, a 16-step action chunk
   through `delta_timestamps`, shuffled, workers = cores) against the Python client's
   `BatchDataset` over HTTP (batch 64, 16-step chunk, the three images at 224 x 224, force
   fields), both delivering torch tensors; prints samples/s of each and the ratio.

LeRobot decodes its AV1 videos (at their recorded size) for every sample; touchline decoded
them once at ingest and serves the training-resolution copy, which is the point.

Needs lerobot 0.6 in a venv of Python 3.12 (see bench/lerobot_tacumi.py) and a release build:
    cargo build --release
    ~/lerobot-venv/bin/python bench/service_vs_lerobot.py --touchline target/release/touchline
"""
import argparse
import json
import os
import pathlib
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request

HERE = pathlib.Path(__file__).resolve().parent


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def timed(iterator, batches, warmup=1):
    it = iter(iterator)
    for _ in range(warmup):
        next(it)
    samples = 0
    started = time.perf_counter()
    for _ in range(batches):
        try:
            batch = next(it)
        except StopIteration:
            break
        samples += len(batch["action"])
    return samples, time.perf_counter() - started


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--touchline", required=True, type=pathlib.Path, help="the touchline binary (release)")
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--batches", type=int, default=15, help="batches timed per loader")
    p.add_argument("--workers", type=int, default=os.cpu_count())
    p.add_argument("--work", type=pathlib.Path, default=None, help="keep files here (default: a temp dir)")
    args = p.parse_args()

    import torch
    import torch.utils.data
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    sys.path.insert(0, str(HERE.parent / "clients" / "python"))
    from touchline_client import Client
    from touchline_client.torch import BatchDataset

    work = args.work or pathlib.Path(tempfile.mkdtemp(prefix="touchline-vs-lerobot-"))
    dataset_dir = work / "tacumi_lerobot"
    store = work / "store"
    if not dataset_dir.exists():
        subprocess.run([sys.executable, str(HERE / "lerobot_tacumi.py"), "--out", str(dataset_dir),
                        "--episodes", str(args.episodes), "--seconds", str(args.seconds)], check=True)
    tl = [str(args.touchline), "--store", str(store)]
    if not store.exists():
        subprocess.run(tl + ["store", "init"], check=True, stdout=subprocess.DEVNULL)
        started = time.perf_counter()
        subprocess.run(tl + ["ingest", str(dataset_dir)], check=True, stdout=subprocess.DEVNULL)
        print(f"touchline ingest: {time.perf_counter() - started:.1f} s")
    token = json.loads(subprocess.run(tl + ["--json", "token", "create", "--name", f"bench-{os.getpid()}", "--role", "reader"],
                                      check=True, capture_output=True, text=True).stdout)["token"]
    port = free_port()
    server = subprocess.Popen(tl + ["serve", "--addr", f"127.0.0.1:{port}"], stderr=subprocess.DEVNULL)
    try:
        base = f"http://127.0.0.1:{port}"
        for _ in range(100):
            try:
                urllib.request.urlopen(base + "/healthz", timeout=1)
                break
            except OSError:
                time.sleep(0.1)

        fps = 30
        lerobot = LeRobotDataset("touchline/tacumi_lerobot", root=dataset_dir,
                                 delta_timestamps={"action": [i / fps for i in range(16)]})
        loader = torch.utils.data.DataLoader(lerobot, batch_size=64, shuffle=True, num_workers=args.workers,
                                             persistent_workers=False)
        lr_samples, lr_seconds = timed(loader, args.batches)
        lr_rate = lr_samples / lr_seconds
        sample = lerobot[0]
        print(f"lerobot {getattr(sys.modules['lerobot'], '__version__', '?')}: LeRobotDataset + DataLoader "
              f"(batch 64, {args.workers} workers, wrist {tuple(sample['observation.images.wrist_cam'].shape)}): "
              f"{lr_samples} samples in {lr_seconds:.2f} s = {lr_rate:.0f} samples/s")

        spec = {"batch_size": 64, "image_side": 224, "chunk": {"horizon": 16},
                "streams": ["wrist_cam", "left_tactile", "right_tactile"], "episodes": {"systems": ["tacumi"]}}
        client = Client(base, token)
        # The first request fits the normaliser; it is not timed.
        next(iter(client.batches(spec, limit=1)))
        epochs = []
        for epoch in range(100):
            epochs.append(BatchDataset(client, spec, epoch=epoch, rank=0, world_size=1))
        chained = (b for d in epochs for b in torch.utils.data.DataLoader(d, batch_size=None, num_workers=0))
        tl_samples, tl_seconds = timed(chained, args.batches)
        tl_rate = tl_samples / tl_seconds
        print(f"touchline: BatchDataset over HTTP (batch 64, 1 stream, images 224 x 224, force fields, negatives): "
              f"{tl_samples} samples in {tl_seconds:.2f} s = {tl_rate:.0f} samples/s")
        print(f"ratio: {tl_rate / lr_rate:.1f}x lerobot's samples/s on {os.cpu_count()} cores")
    finally:
        server.terminate()
        server.wait(timeout=60)


if __name__ == "__main__":
    main()
