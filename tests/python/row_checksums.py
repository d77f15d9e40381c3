#!/usr/bin/env python3
"""Recomputes the `_row_crc32` and `_value_crc32` columns of touchline data files from the
byte encoding that docs/FORMAT.md ("Row checksums") gives, with pyarrow and zlib only, and
prints JSON: rows checked, rows whose row checksum disagrees and values whose value checksum
disagrees, per file (tests/pairs.rs runs it on a real store). `_value_crc32` is read in either
layout: `fixed_size_binary(4n)` of little-endian u32s (7) or a `uint32[n]` list (4 to 6).

    pip install pyarrow
    python3 tests/python/row_checksums.py data/frames/<uuid>.parquet ...
"""
import json
import struct
import sys
import zlib

import pyarrow as pa
import pyarrow.parquet as pq

FIXED = {
    pa.uint8(): "<B", pa.uint16(): "<H", pa.uint32(): "<I", pa.uint64(): "<Q",
    pa.int8(): "<b", pa.int16(): "<h", pa.int32(): "<i", pa.int64(): "<q",
    pa.float32(): "<f", pa.float64(): "<d",
}


def encode(value, typ, nullable, out):
    """Appends the bytes of one value of type `typ` to `out`."""
    if nullable:
        if value is None:
            out.append(0)
            return
        out.append(1)
    if typ in FIXED:
        if pa.types.is_floating(typ) and value != value:
            # NaN: its bits as written are not kept by as_py(); touchline writes none here.
            raise ValueError("NaN value")
        out += struct.pack(FIXED[typ], value)
    elif pa.types.is_boolean(typ):
        out.append(1 if value else 0)
    elif pa.types.is_string(typ):
        data = value.encode("utf-8")
        out += struct.pack("<I", len(data)) + data
    elif pa.types.is_fixed_size_binary(typ):
        out += value
    elif pa.types.is_binary(typ):
        out += struct.pack("<I", len(value)) + value
    elif pa.types.is_fixed_size_list(typ):
        for item in value:
            encode(item, typ.value_type, typ.value_field.nullable, out)
    elif pa.types.is_list(typ):
        out += struct.pack("<I", len(value))
        for item in value:
            encode(item, typ.value_type, typ.value_field.nullable, out)
    else:
        raise TypeError(f"no encoding for {typ}")


def value_entries(value, width):
    """The `width` CRCs of one row's `_value_crc32`, in either layout."""
    if isinstance(value, bytes):
        return list(struct.unpack(f"<{width}I", value))
    return list(value)


def check(path):
    table = pq.read_table(path)
    fields = [f for f in table.schema if f.name != "_row_crc32"]
    own = [f for f in fields if f.name != "_value_crc32"]
    stored = table.column("_row_crc32").to_pylist()
    columns = [table.column(f.name).to_pylist() for f in fields]
    sums = table.column("_value_crc32").to_pylist() if "_value_crc32" in table.schema.names else None
    bad = bad_values = 0
    for row, expected in enumerate(stored):
        out = bytearray()
        for field, column in zip(fields, columns):
            encode(column[row], field.type, field.nullable, out)
        if zlib.crc32(bytes(out)) != expected:
            bad += 1
        if sums is not None:
            entries = value_entries(sums[row], len(own))
            for k, (field, column) in enumerate(zip(own, columns)):
                one = bytearray()
                encode(column[row], field.type, field.nullable, one)
                bad_values += zlib.crc32(bytes(one)) != entries[k]
    return {"rows": len(stored), "mismatches": bad, "value_mismatches": bad_values, "value_checked": sums is not None}


if __name__ == "__main__":
    print(json.dumps({path: check(path) for path in sys.argv[1:]}))
