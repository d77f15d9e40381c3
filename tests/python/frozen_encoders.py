"""touchline_client.encoders against the store (tests/cpm_torch.rs).

    python frozen_encoders.py resnet OUT.safetensors
        torchvision's resnet18 with random weights (seed 7) saved as a state dict, as a lab
        saves its encoder for `touchline embed --encoder resnet18:FILE`.

    python frozen_encoders.py check EXPORT INPUTS.safetensors DINOV2_DIR RESNET_FILE REPORT.json
        EXPORT: a CPM trained on DINOv2 and ResNet18 embeddings; INPUTS (written by the test):
        `raw.K` sensor images, `raw.K.copy` their training copies as ingest made them,
        `raw.K.<stream>` the encoder's embedding of that copy as `touchline embed` made it,
        `stored.<stream>` the stored images of a batch's samples and steps, `table.<stream>`
        those frames' rows of the embeddings table. Writes the worst differences.
"""
import json
import pathlib
import sys

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from touchline_client.cpm import Cpm
from touchline_client.encoders import EncoderMismatch, FrozenEncoders, resize_square


def as_image(t: torch.Tensor) -> np.ndarray:
    return t.to(torch.uint8).numpy()


def make_resnet(out: pathlib.Path) -> None:
    import torchvision

    torch.manual_seed(7)
    model = torchvision.models.resnet18(weights=None)
    with torch.no_grad():
        # Batch norms with statistics of their own, so that eval mode is not the identity.
        for name, buffer in model.named_buffers():
            if name.endswith("running_mean"):
                buffer.copy_(0.1 * torch.randn_like(buffer))
            elif name.endswith("running_var"):
                buffer.copy_(1.0 + 0.25 * torch.rand_like(buffer))
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(out))


def check(export: pathlib.Path, inputs_path: pathlib.Path, dinov2: pathlib.Path, resnet: pathlib.Path,
          report_path: pathlib.Path) -> None:
    inputs = load_file(str(inputs_path))
    config = json.loads((export / "cpm.json").read_text())["cpm"]
    embedded = [s for s in config["streams"] if s["input"]["kind"] == "embeddings"]
    by_kind = {"dinov2": dinov2, "resnet18": resnet}
    paths = {s["name"]: by_kind[s["frozen_encoder"]["kind"]] for s in embedded}
    encoders = FrozenEncoders.from_export(export, paths)
    report = {"copies_equal": 0, "raw_embeddings": 0.0, "stored_embeddings": 0.0}
    k = 0
    while f"raw.{k}" in inputs:
        raw = as_image(inputs[f"raw.{k}"])
        copy = resize_square(raw, 224)
        report["copies_equal"] += int(np.array_equal(copy, as_image(inputs[f"raw.{k}.copy"])))
        for stream in paths:
            ours = encoders.encoders[stream].embed([raw])[0]
            diff = float((ours - inputs[f"raw.{k}.{stream}"]).abs().max())
            report["raw_embeddings"] = max(report["raw_embeddings"], diff)
        k += 1
    n_obs = int(config["n_obs"])
    images, from_table = {}, []
    for stream in config["streams"]:
        name = stream["name"]
        stored = inputs[f"stored.{name}"]
        frames = [as_image(t) for t in stored]
        ours = encoders.encoders[name].embed(frames)
        table = inputs[f"table.{name}"]
        report["stored_embeddings"] = max(report["stored_embeddings"], float((ours - table).abs().max()))
        b = len(frames) // n_obs
        images[name] = [frames[i * n_obs:(i + 1) * n_obs] for i in range(b)]
        from_table.append(table.reshape(b, n_obs * table.shape[1], table.shape[2]))
    cpm = Cpm.from_export(export).eval()
    with torch.no_grad():
        force = inputs.get("force")
        b = from_table[0].shape[0]
        o_images = cpm.observe(streams=encoders.streams(images), force=force, batch=b)
        o_table = cpm.observe(streams=from_table, force=force, batch=b)
    report["observation"] = float((o_images - o_table).abs().max())
    report["observation_norm"] = float(o_table.norm(dim=1).mean())
    # The DINOv2 weights where the ResNet18's belong: refused, naming the stream and weights.
    wrong = {name: dinov2 for name in paths}
    wrong.update({name: dinov2 / "model.safetensors" for name, path in paths.items() if path == resnet})
    try:
        FrozenEncoders.from_export(export, wrong)
        report["wrong_weights"] = "accepted"
    except EncoderMismatch as e:
        report["wrong_weights"] = str(e)
    report_path.write_text(json.dumps(report, indent=2))
    print(json.dumps(report))


if __name__ == "__main__":
    if sys.argv[1] == "resnet":
        make_resnet(pathlib.Path(sys.argv[2]))
    else:
        check(*(pathlib.Path(p) for p in sys.argv[2:7]))
