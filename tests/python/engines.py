"""Reads one touchline snapshot with the engines labs already run (pyarrow, polars, DuckDB)
from the exact file list `touchline store files --json` printed, and prints what each saw
as one JSON document: rows per table, frames per system (frames joined to episodes on
episode_id), and the sum of frames.timestamp_s.

usage: engines.py FILES_JSON DUCKDB_SQL [S3_ENDPOINT]

With an S3 endpoint the files are s3:// URLs: pyarrow reads them with its S3FileSystem,
polars with its object-store reader, DuckDB through an fsspec filesystem (s3fs) registered
on the connection (its httpfs extension downloads from extensions.duckdb.org, which this
machine cannot reach; with httpfs the same SQL reads the same URLs).
"""

import json
import os
import sys

import duckdb
import polars as pl
import pyarrow.parquet as pq

files_json, sql_path = sys.argv[1], sys.argv[2]
endpoint = sys.argv[3] if len(sys.argv) > 3 else None
files = json.load(open(files_json))
by_table = {}
for f in files:
    by_table.setdefault(f["table"], []).append(f["url"])

key = os.environ.get("AWS_ACCESS_KEY_ID", "")
secret = os.environ.get("AWS_SECRET_ACCESS_KEY", "")
out = {}

# pyarrow
fs = None
if endpoint:
    from pyarrow import fs as pafs

    scheme, host = endpoint.split("://", 1)
    fs = pafs.S3FileSystem(
        endpoint_override=host, scheme=scheme, access_key=key, secret_key=secret, region="us-east-1"
    )


def arrow_table(urls, columns=None):
    paths = [u.removeprefix("s3://") for u in urls] if fs else urls
    return pq.ParquetDataset(paths, filesystem=fs).read(columns=columns)


rows = {t: arrow_table(urls, columns=["episode_id"]).num_rows for t, urls in by_table.items()}
episodes = arrow_table(by_table["episodes"], ["episode_id", "system"]).to_pylist()
system_of = {e["episode_id"]: e["system"] for e in episodes}
frames = arrow_table(by_table["frames"], ["episode_id", "timestamp_s"])
per_system = {}
for episode_id in frames.column("episode_id").to_pylist():
    per_system[system_of[episode_id]] = per_system.get(system_of[episode_id], 0) + 1
import pyarrow.compute as pc

out["pyarrow"] = {
    "rows": rows,
    "system_frames": per_system,
    "timestamp_sum": pc.sum(frames.column("timestamp_s")).as_py(),
}

# polars
storage = None
if endpoint:
    storage = {
        "aws_endpoint_url": endpoint,
        "aws_access_key_id": key,
        "aws_secret_access_key": secret,
        "aws_region": "us-east-1",
        "aws_allow_http": "true",
    }


def scan(urls):
    return pl.scan_parquet(urls, storage_options=storage)


prows = {t: scan(urls).select(pl.len()).collect().item() for t, urls in by_table.items()}
joined = scan(by_table["frames"]).join(scan(by_table["episodes"]).select("episode_id", "system"), on="episode_id")
counts = joined.group_by("system").agg(pl.len().alias("n")).collect()
out["polars"] = {
    "rows": prows,
    "system_frames": {r["system"]: r["n"] for r in counts.to_dicts()},
    "timestamp_sum": scan(by_table["frames"]).select(pl.col("timestamp_s").sum()).collect().item(),
}

# DuckDB, through the views `touchline store files --sql duckdb` wrote
con = duckdb.connect()
if endpoint:
    import s3fs

    con.register_filesystem(
        s3fs.S3FileSystem(key=key, secret=secret, client_kwargs={"endpoint_url": endpoint, "region_name": "us-east-1"})
    )
con.execute(open(sql_path).read())
drows = {t: con.execute(f"SELECT count(*) FROM {t.replace('.', '_')}").fetchone()[0] for t in by_table}
dsys = con.execute(
    "SELECT e.system, count(*) FROM frames f JOIN episodes e USING (episode_id) GROUP BY e.system"
).fetchall()
out["duckdb"] = {
    "rows": drows,
    "system_frames": {s: n for s, n in dsys},
    "timestamp_sum": con.execute("SELECT sum(timestamp_s) FROM frames").fetchone()[0],
}
print(json.dumps(out))
