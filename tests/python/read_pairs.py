#!/usr/bin/env python3
"""Reads a `touchline pairs --out` Arrow IPC stream the way a PyTorch data loader would, and
prints what it found as JSON (tests/pairs.rs compares it with what Rust wrote).

    pip install pyarrow numpy
    python3 tests/python/read_pairs.py epoch.arrows
"""
import json
import sys

import numpy as np
import pyarrow as pa


def tensor(column, field):
    """A fixed-size-list column as an ndarray of shape [rows, *field.metadata['shape']]."""
    shape = json.loads(field.metadata[b"shape"])
    values = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    flat = values.flatten().to_numpy(zero_copy_only=False)
    return flat.reshape([len(values)] + shape)


def main(path):
    with pa.OSFile(path, "rb") as source:
        table = pa.ipc.open_stream(source).read_all()
    schema = table.schema
    described = json.loads(schema.metadata[b"touchline.pairs"])
    out = {"rows": table.num_rows, "columns": schema.names, "store_version": described["store_version"]}
    images = [n for n in schema.names if n.startswith("observation.images.")]
    for name in images:
        array = tensor(table[name], schema.field(name))
        assert array.dtype == np.uint8, array.dtype
        out[name] = {"shape": list(array.shape), "sum": int(array.astype(np.uint64).sum())}
    action = tensor(table["action"], schema.field("action"))
    assert action.dtype == np.float32, action.dtype
    out["action"] = {"shape": list(action.shape), "sum": float(action.astype(np.float64).sum())}
    noise = table["noise"].combine_chunks()
    out["noised_rows"] = int(len(noise) - noise.null_count)
    steps = table["noise_step"].to_numpy(zero_copy_only=False)
    out["noise_steps"] = [None if np.isnan(k) else int(k) for k in steps.astype(np.float64)]
    out["sample_index"] = table["sample_index"].to_pylist()
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main(sys.argv[1])
