"""Frames per collection system of one touchline snapshot, computed by Spark (pyspark) and
by Ray Data from the snapshot's own file list, and compared with `touchline store info`.

    touchline --store lab-store store files --json > files.json
    touchline --store lab-store --json store info > info.json
    pip install pyspark "ray[data]" aiohttp   # pyspark needs a Java runtime (default-jre-headless)
    python examples/engines/frames_per_system.py files.json info.json [spark|ray ...]

Run here (2026-12-16) with pyspark 4.3.0 on OpenJDK 17 and ray 2.61.0 over a store of the
three systems' test fixtures: both print the frames per system of `touchline store info`
({'slam-umi': 21, 'tacumi': 35, 'vr-teleop': 61}) and exit 0. Not part of CI: a JVM and
Ray are a large install for one aggregate that tests/engines.rs checks with pyarrow, polars
and DuckDB.

Reading `data/frames/` as a directory would take the files of every version at once (older
versions' files stay until `store gc`), so both engines get exactly the list of one version.
For a store in S3, Spark wants `s3a://` URLs and the hadoop-aws package
(`--packages org.apache.hadoop:hadoop-aws:<hadoop version>`); Ray reads `s3://` through
pyarrow's S3 filesystem (AWS_ENDPOINT_URL etc. for another server than AWS).
"""

import json
import sys

files_json, info_json = sys.argv[1], sys.argv[2]
engines = sys.argv[3:] or ["spark", "ray"]
files = json.load(open(files_json))
info = json.load(open(info_json))
urls = {t: [f["url"] for f in files if f["table"] == t] for t in ("episodes", "frames")}
expected = {s: n for s, n in info["system_frames"].items() if n > 0}
failed = False


def report(engine, got):
    global failed
    ok = got == expected
    failed |= not ok
    print(f"{engine}: frames per system {got} {'==' if ok else '!='} touchline store info {expected}")


if "spark" in engines:
    from pyspark.sql import SparkSession

    spark = SparkSession.builder.master("local[2]").appName("touchline").getOrCreate()
    s3a = [u.replace("s3://", "s3a://", 1) for u in urls["frames"]]
    frames = spark.read.parquet(*s3a).select("episode_id")
    episodes = spark.read.parquet(*[u.replace("s3://", "s3a://", 1) for u in urls["episodes"]])
    rows = frames.join(episodes.select("episode_id", "system"), "episode_id").groupBy("system").count().collect()
    report("spark", {r["system"]: r["count"] for r in rows})
    spark.stop()

if "ray" in engines:
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    episodes = ray.data.read_parquet(urls["episodes"], columns=["episode_id", "system"]).to_pandas()
    system_of = dict(zip(episodes["episode_id"], episodes["system"]))
    frames = ray.data.read_parquet(urls["frames"], columns=["episode_id"])
    counts = frames.map_batches(
        lambda b: {"system": [system_of[e] for e in b["episode_id"]]}, batch_format="numpy"
    ).groupby("system").count().to_pandas()
    report("ray", {r["system"]: int(r["count()"]) for _, r in counts.iterrows()})
    ray.shutdown()

sys.exit(1 if failed else 0)
