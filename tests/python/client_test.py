"""The Python client against a live server (run by tests/python_client.rs).

usage: client_test.py BASE_URL UPLOADER_TOKEN READER_TOKEN RECORDING SPEC_JSON OUT_ARROWS

Uploads the recording, waits for its job, streams the batches of the spec, checks
resumption from a cursor and the zero-copy conversion, writes the batches it received to
OUT_ARROWS (the Rust side compares them with the sampler's own), and, where torch is
installed, iterates the torch dataset.
"""

import json
import sys

import numpy as np
import pyarrow as pa

from touchline_client import Client, ServiceError, to_numpy


def main():
    base, uploader_token, reader_token, recording, spec_json, out = sys.argv[1:7]
    spec = json.loads(spec_json)
    uploader = Client(base, uploader_token)
    accepted = uploader.upload(recording)
    assert accepted["duplicate"] is False, accepted
    job = uploader.wait(accepted["job"]["id"], timeout=300)
    assert job["state"] == "succeeded", job
    again = uploader.upload(recording)
    assert again["duplicate"] is True and again["job"]["id"] == job["id"], again

    reader = Client(base, reader_token)
    try:
        reader.upload(recording)
        raise AssertionError("a reader token may not upload")
    except ServiceError as error:
        assert error.status == 403, error

    page = reader.episodes(system="vr-teleop")
    assert page["total"] >= 1, page

    batches = list(reader.batches(spec, version=job["version"]))
    assert len(batches) >= 2, f"{len(batches)} batches"
    resumed = list(reader.batches(spec, version=job["version"], start_batch=1))
    assert len(resumed) == len(batches) - 1
    assert all(a.equals(b) for a, b in zip(resumed, batches[1:])), "resumed batches differ"
    shards = [list(reader.batches(spec, version=job["version"], rank=r, world_size=2)) for r in range(2)]
    assert sum(len(s) for s in shards) == len(batches)

    arrays = to_numpy(batches[0])
    action = arrays["action"]
    field = batches[0].schema.field("action")
    assert list(action.shape[1:]) == json.loads(field.metadata[b"shape"]), action.shape
    assert not action.flags.owndata, "float columns are views of the Arrow buffers"
    assert action.dtype == np.float32
    np.testing.assert_array_equal(
        action.reshape(len(action), -1),
        np.asarray(batches[0].column("action").to_pylist(), dtype=np.float32),
    )

    with pa.OSFile(out, "wb") as sink:
        with pa.ipc.new_stream(sink, batches[0].schema) as writer:
            for batch in batches:
                writer.write_batch(batch)

    try:
        import torch  # noqa: F401
    except ImportError:
        print("NOTICE: torch not installed: BatchDataset not exercised (pip install torch to run it)")
        return
    import torch.utils.data
    from touchline_client.torch import BatchDataset

    dataset = BatchDataset(reader, spec, version=job["version"], rank=0, world_size=1)
    seen = [b for b in torch.utils.data.DataLoader(dataset, batch_size=None, num_workers=0)]
    assert len(seen) == len(batches)
    assert torch.equal(seen[0]["action"], torch.from_numpy(to_numpy(batches[0])["action"]))
    assert dataset.state_dict() == {"epoch": 0, "start_batch": len(batches)}
    print("torch BatchDataset: ok")


if __name__ == "__main__":
    main()
