//! touchline past one machine: the store in an S3 bucket (moto's server), the service's state
//! in PostgreSQL, two `touchline serve` replicas that run no jobs and two `touchline worker`
//! processes, each with its own service directory (its own disk). Uploads land exactly once
//! when a worker is killed during a job; replicas answer batch requests byte for byte alike;
//! a stream cut by a dying replica resumes on the other from its cursor.
//!
//! It runs twice where it may: on loopback, and as a cluster of network namespaces (iproute2:
//! `ip netns`, one veth per host on a bridge; as root), where each host has its own address,
//! PostgreSQL and the S3 server run on their own hosts, and one worker's host is also cut off
//! the network (its link brought down) while it holds a job. Without the rights to create
//! namespaces it says so and runs the loopback part only.

#![allow(clippy::too_many_lines, clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests may fail loudly

mod support;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use futures::StreamExt;
use support::s3;
use touchline_api::{BatchRequest, Cursor, Db, JobState, Role};
use touchline_client::Client;
use touchline_store::{CollectionSystem, Store};
use touchline_transforms::PairSpec;

const WAIT: Duration = Duration::from_secs(240);
const LEASE_S: u64 = 2;

/// A machine of the cluster: its network namespace (none on loopback) and address.
#[derive(Debug, Clone)]
struct Host {
    name: &'static str,
    ns: Option<String>,
    ip: String,
    /// The root namespace's end of its veth (brought down to cut the host off).
    link: Option<String>,
}

impl Host {
    fn command(&self, program: &str) -> Command {
        match &self.ns {
            Some(ns) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", ns, program]);
                c
            }
            None => Command::new(program),
        }
    }
}

fn ip(args: &[&str]) -> bool {
    Command::new("ip")
        .args(args)
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

fn must(args: &[&str]) {
    assert!(ip(args), "ip {}", args.join(" "));
}

/// Network namespaces on one bridge, removed on drop.
struct Net {
    bridge: String,
    namespaces: Vec<String>,
}

impl Drop for Net {
    fn drop(&mut self) {
        for ns in &self.namespaces {
            ip(&["netns", "del", ns]);
        }
        ip(&["link", "del", &self.bridge]);
    }
}

/// The six hosts on loopback.
fn loopback_hosts() -> Vec<Host> {
    ["s3", "db", "r1", "r2", "w1", "w2"]
        .into_iter()
        .map(|name| Host {
            name,
            ns: None,
            ip: "127.0.0.1".into(),
            link: None,
        })
        .collect()
}

/// The six hosts as namespaces `tl<run><name>` with addresses 10.77.<run>.2.., or why not.
fn namespace_hosts() -> Result<(Net, Vec<Host>), String> {
    let run = std::process::id() % 200 + 20;
    let probe = format!("tl{run}probe");
    if !ip(&["netns", "add", &probe]) {
        return Err("`ip netns add` is not permitted here (needs root or CAP_SYS_ADMIN, and iproute2)".into());
    }
    ip(&["netns", "del", &probe]);
    let bridge = format!("tl{run}br");
    let mut net = Net {
        bridge: bridge.clone(),
        namespaces: Vec::new(),
    };
    must(&["link", "add", &bridge, "type", "bridge"]);
    must(&["addr", "add", &format!("10.77.{run}.1/24"), "dev", &bridge]);
    must(&["link", "set", &bridge, "up"]);
    let mut hosts = Vec::new();
    for (k, name) in ["s3", "db", "r1", "r2", "w1", "w2"].into_iter().enumerate() {
        let ns = format!("tl{run}{name}");
        let (outer, inner) = (format!("tl{run}{name}h"), format!("tl{run}{name}n"));
        must(&["netns", "add", &ns]);
        net.namespaces.push(ns.clone());
        must(&["link", "add", &outer, "type", "veth", "peer", "name", &inner]);
        must(&["link", "set", &inner, "netns", &ns]);
        must(&["link", "set", &outer, "master", &bridge]);
        must(&["link", "set", &outer, "up"]);
        let address = format!("10.77.{run}.{}", k + 2);
        must(&["-n", &ns, "addr", "add", &format!("{address}/24"), "dev", &inner]);
        must(&["-n", &ns, "link", "set", &inner, "up"]);
        must(&["-n", &ns, "link", "set", "lo", "up"]);
        hosts.push(Host {
            name,
            ns: Some(ns),
            ip: address,
            link: Some(outer),
        });
    }
    Ok((net, hosts))
}

/// A PostgreSQL server of its own on `host` (initdb into `dir`), as the `postgres` user.
struct Postgres {
    child: Child,
    url: String,
}

impl Drop for Postgres {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The directory of `initdb` and `postgres` (Debian's postgresql package).
fn postgres_bin() -> Option<PathBuf> {
    std::fs::read_dir("/usr/lib/postgresql")
        .ok()?
        .flatten()
        .map(|e| e.path().join("bin"))
        .find(|b| b.join("initdb").exists())
}

fn postgres_on(host: &Host, dir: &Path) -> Postgres {
    let bin = postgres_bin().expect("initdb");
    let data = dir.join("pgdata");
    std::fs::create_dir_all(&data).unwrap();
    // The postgres user must reach its directory through the test's temporary ones.
    let mut ancestor = Some(dir);
    while let Some(path) = ancestor.filter(|p| p.starts_with(std::env::temp_dir()) && *p != std::env::temp_dir()) {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o755)).unwrap();
        ancestor = path.parent();
    }
    let chown = Command::new("chown")
        .args(["-R", "postgres:postgres"])
        .arg(dir)
        .status()
        .unwrap();
    assert!(chown.success());
    let status = Command::new("runuser")
        .args(["-u", "postgres", "--"])
        .arg(bin.join("initdb"))
        .args(["-U", "postgres", "--auth=trust", "-D"])
        .arg(&data)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(status.success(), "initdb");
    // The other hosts connect over the bridge: initdb trusts only loopback.
    let hba = data.join("pg_hba.conf");
    let mut rules = std::fs::read_to_string(&hba).unwrap();
    rules.push_str("host all all 10.77.0.0/16 trust\n");
    std::fs::write(&hba, rules).unwrap();
    let child = host
        .command("runuser")
        .args(["-u", "postgres", "--"])
        .arg(bin.join("postgres"))
        .arg("-D")
        .arg(&data)
        .args(["-c", &format!("listen_addresses={}", host.ip), "-c", "port=5432"])
        .args(["-c", &format!("unix_socket_directories={}", dir.display())])
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.with_extension("log")).unwrap())
        .spawn()
        .unwrap();
    Postgres {
        child,
        url: format!("postgres://postgres@{}:5432/postgres", host.ip),
    }
}

/// A `touchline` process on a host, killed on drop.
struct Proc {
    child: Child,
    host: Host,
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

struct Cluster<'a> {
    hosts: &'a [Host],
    s3: &'a s3::S3Server,
    location: String,
    database: String,
    dir: &'a Path,
}

impl Cluster<'_> {
    fn host(&self, name: &str) -> &Host {
        self.hosts.iter().find(|h| h.name == name).unwrap()
    }

    fn touchline(&self, host: &Host, args: &[&str], env: &[(&str, String)]) -> Proc {
        let service_dir = self.dir.join(format!("{}-service", host.name));
        let log = std::fs::File::create(self.dir.join(format!("{}-{}.log", host.name, args[0]))).unwrap();
        let child = host
            .command(&touchline_bin())
            .args(["--store", &self.location])
            .args(args)
            .env_remove("TOUCHLINE_CONFIG")
            .env("RUST_LOG", "info")
            .envs(self.s3.env())
            .env("TOUCHLINE_DATABASE", &self.database)
            .env("TOUCHLINE__SERVICE__DIR", &service_dir)
            .env("TOUCHLINE__SERVICE__JOB_LEASE_S", LEASE_S.to_string())
            .env("TOUCHLINE__SERVICE__SHUTDOWN_GRACE_S", "0")
            .envs(env.iter().map(|(k, v)| (*k, v.clone())))
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .unwrap();
        Proc {
            child,
            host: host.clone(),
        }
    }

    /// A replica that runs no jobs, and its base URL once it answers.
    async fn replica(&self, name: &str, port: u16) -> (Proc, String) {
        let host = self.host(name);
        let addr = format!("{}:{port}", host.ip);
        let proc = self.touchline(
            host,
            &["serve", "--addr", &addr],
            &[("TOUCHLINE__SERVICE__JOB_RUNNERS", "0".into())],
        );
        let base = format!("http://{addr}");
        let started = Instant::now();
        while !reqwest::get(format!("{base}/healthz"))
            .await
            .is_ok_and(|r| r.status().is_success())
        {
            assert!(started.elapsed() < WAIT, "replica {name} did not start");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        (proc, base)
    }

    fn worker(&self, name: &str) -> Proc {
        self.touchline(self.host(name), &["worker"], &[])
    }
}

/// The binary the hosts run: `TOUCHLINE_BIN` (a release build, for the figures), else the
/// one cargo built for this test.
fn touchline_bin() -> String {
    std::env::var("TOUCHLINE_BIN").unwrap_or_else(|_| env!("CARGO_BIN_EXE_touchline").to_owned())
}

/// A free port on loopback (the namespaces' hosts each have their own addresses).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The pid in a job's owner (`<pid>-<uuid>`), while it runs.
async fn running_owner(database: &str, job: &str) -> Option<u32> {
    sqlx::any::install_default_drivers();
    let mut conn = <sqlx::AnyConnection as sqlx::Connection>::connect(database)
        .await
        .ok()?;
    let row: Option<(String, String, String)> =
        sqlx::query_as("SELECT state, stage, COALESCE(owner, '') FROM jobs WHERE id = $1")
            .bind(job)
            .fetch_optional(&mut conn)
            .await
            .ok()?;
    let (state, stage, owner) = row?;
    // Claimed and started: a worker is fetching, unpacking or ingesting it.
    (state == "running" && stage != "queued")
        .then(|| owner.split('-').next()?.parse().ok())
        .flatten()
}

/// Two distinct TacUMI recordings from the LeRobot fixture: as it is, and a copy whose
/// `meta/info.json` ends in one more newline (other bytes, so another source and episodes).
fn recordings(dir: &Path) -> [PathBuf; 2] {
    let fixture = support::fixtures().join("lerobot/v30");
    let (first, second) = (dir.join("tacumi-a.zip"), dir.join("tacumi-b.zip"));
    support::zip_folder(&fixture, "tacumi-a", &first);
    let copy = dir.join("tacumi-b");
    support::copy_dir(&fixture, &copy);
    let info = copy.join("meta/info.json");
    let mut text = std::fs::read_to_string(&info).unwrap();
    text.push('\n');
    std::fs::write(&info, text).unwrap();
    support::zip_folder(&copy, "tacumi-b", &second);
    [first, second]
}

fn signal(proc: &Proc, name: &str) {
    let status = Command::new("kill")
        .args([name, &proc.child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success(), "kill {name}");
}

/// What happens to the worker holding the job.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Fault {
    /// SIGKILL while it holds the job.
    Kill,
    /// Its host's link brought down while it holds the job, and up again once the job is over
    /// (its worker then finds its lease taken: nothing lands twice).
    CutLink,
}

/// Uploads `archive` at `client` so that the first worker takes its job (the others are
/// stopped with SIGSTOP until it has), then applies `fault` to that worker; another worker
/// takes the job over once its lease lapses.
async fn take_over(
    cluster: &Cluster<'_>,
    client: &Client,
    archive: &Path,
    workers: &mut Vec<Proc>,
    fault: Fault,
) -> touchline_api::JobRow {
    for worker in workers.iter() {
        signal(worker, "-STOP");
    }
    let accepted = client.upload(archive, None).await.unwrap();
    assert!(!accepted.duplicate);
    let victim = workers.remove(0);
    signal(&victim, "-CONT");
    let started = Instant::now();
    while running_owner(&cluster.database, &accepted.job.id).await != Some(victim.child.id()) {
        assert!(started.elapsed() < WAIT, "the worker did not take the job");
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    let link = victim.host.link.clone();
    let cut = match fault {
        Fault::Kill => {
            drop(victim);
            None
        }
        Fault::CutLink => {
            must(&["link", "set", link.as_deref().unwrap(), "down"]);
            Some(victim)
        }
    };
    for worker in workers.iter() {
        signal(worker, "-CONT");
    }
    let job = client.wait_job(&accepted.job.id, WAIT).await.unwrap();
    if let Some(victim) = cut {
        must(&["link", "set", link.as_deref().unwrap(), "up"]);
        workers.push(victim);
    }
    assert_eq!(job.state, JobState::Succeeded, "{:?}", job.error);
    assert!(job.attempts >= 2, "taken over after the lease lapsed: {job:?}");
    job
}

async fn run_cluster(hosts: &[Host], s3: &s3::S3Server, database: String, dir: &Path, namespaces: bool) {
    let location = s3.fresh_location();
    let store = Store::builder(&location)
        .with_s3(s3.settings())
        .init_if_missing()
        .open()
        .await
        .unwrap();
    let cluster = Cluster {
        hosts,
        s3,
        location: location.display(),
        database: database.clone(),
        dir,
    };
    let db = Db::connect(&database).await.unwrap();
    let uploader = db.create_token("uploader", Role::Uploader).await.unwrap().token;
    let reader = db.create_token("reader", Role::Reader).await.unwrap().token;
    let port = |p: u16| if namespaces { p } else { free_port() };
    let (r1, base1) = cluster.replica("r1", port(8080)).await;
    let (_r2, base2) = cluster.replica("r2", port(8080)).await;
    let mut workers = vec![cluster.worker("w1"), cluster.worker("w2")];
    let one = Client::new(&base1, &uploader).unwrap();
    let two = Client::new(&base2, &uploader).unwrap();

    let long = recordings(dir);
    // A worker killed during a job: the other takes it over, and a new worker starts.
    let first = take_over(&cluster, &one, &long[0], &mut workers, Fault::Kill).await;
    workers.push(cluster.worker("w1"));
    // Uploads at either replica, run by whichever worker.
    let mut jobs = vec![first];
    for (client, recording) in [
        (&two, support::fixtures().join("vr_teleop/clean/vr_demo_0.mcap")),
        (&one, support::fixtures().join("slam_umi/dataset.zarr.zip")),
    ] {
        let accepted = client.upload(&recording, None).await.unwrap();
        let job = client.wait_job(&accepted.job.id, WAIT).await.unwrap();
        assert_eq!(job.state, JobState::Succeeded, "{:?}", job.error);
        jobs.push(job);
    }
    if namespaces {
        // A worker's host cut off the network while it holds a job.
        jobs.push(take_over(&cluster, &two, &long[1], &mut workers, Fault::CutLink).await);
    }

    // Every upload landed exactly once.
    let snapshot = store.snapshot(None).await.unwrap();
    let manifest = snapshot.manifest();
    assert_eq!(manifest.sources.len(), jobs.len(), "one source per upload");
    let mut shas: Vec<_> = manifest.sources.iter().map(|s| s.sha256.clone()).collect();
    shas.sort();
    shas.dedup();
    assert_eq!(shas.len(), jobs.len());
    let reported: usize = jobs
        .iter()
        .map(|j| j.report.as_ref().unwrap()["episodes"].as_array().unwrap().len())
        .sum();
    let episodes = snapshot.episodes().await.unwrap();
    assert_eq!(episodes.len(), reported, "each job's episodes once");
    assert!(store.verify(None).await.unwrap().ok());

    // Both replicas answer a batch request with the same bytes.
    let request = BatchRequest {
        spec: PairSpec {
            batch_size: 8,
            image_side: Some(32),
            seed: 3,
            episodes: touchline_transforms::EpisodeFilter {
                systems: vec![CollectionSystem::TacUmi],
                ..Default::default()
            },
            ..Default::default()
        },
        cursor: Cursor {
            version: Some(snapshot.version()),
            limit: Some(8),
            ..Cursor::default()
        },
    };
    let readers = (
        Client::new(&base1, &reader).unwrap(),
        Client::new(&base2, &reader).unwrap(),
    );
    let a = readers.0.batch_bytes(&request).await.unwrap().bytes().await.unwrap();
    let b = readers.1.batch_bytes(&request).await.unwrap().bytes().await.unwrap();
    assert!(a == b, "replicas differ: {} vs {} bytes", a.len(), b.len());
    let all = support::decode(&a);
    assert!(all.len() >= 4, "enough batches to cut a stream: {}", all.len());

    // A stream cut by its replica's death resumes on the other from its cursor.
    let mut stream = readers.0.batches(&request).await.unwrap();
    let mut got = Vec::new();
    for _ in 0..2 {
        got.push(stream.next().await.unwrap().unwrap());
    }
    drop(r1);
    let rest = BatchRequest {
        cursor: Cursor {
            start_batch: got.len(),
            // The limit counts from the cursor.
            limit: request.cursor.limit.map(|l| l - got.len()),
            ..request.cursor.clone()
        },
        ..request.clone()
    };
    let mut resumed = readers.1.batches(&rest).await.unwrap();
    while let Some(batch) = resumed.next().await {
        got.push(batch.unwrap());
    }
    assert_eq!(
        got.len(),
        all.len(),
        "the resumed stream has the whole stream's batches"
    );
    assert!(got == all, "the resumed stream is the whole stream");
    eprintln!(
        "cluster ({}): {} uploads landed once ({} episodes), {} batches identical at both replicas, a stream resumed after its replica died",
        if namespaces { "network namespaces" } else { "loopback" },
        jobs.len(),
        episodes.len(),
        all.len()
    );
}

#[test]
fn uploads_land_once_and_streams_complete_when_hosts_die() {
    let Some(server) = s3::server("uploads_land_once_and_streams_complete_when_hosts_die") else {
        return;
    };
    let kinds = support::database_kinds();
    if !kinds.contains(&"postgres") {
        return; // database_kinds said why.
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(4)
        .enable_all()
        .build()
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let loopback = dir.path().join("loopback");
    std::fs::create_dir_all(&loopback).unwrap();
    runtime.block_on(async {
        let database = support::fresh_database("postgres", &loopback).await;
        run_cluster(&loopback_hosts(), server, database, &loopback, false).await;
    });

    let hosts = match postgres_bin() {
        None => Err("PostgreSQL's server binaries (initdb, postgres) are not in /usr/lib/postgresql".to_owned()),
        Some(_) => namespace_hosts(),
    };
    match hosts {
        Err(why) => {
            use std::io::Write;
            let _ = writeln!(
                std::io::stderr(),
                "NOTICE: the network-namespace cluster SKIPPED: {why}; the loopback cluster ran"
            );
            assert!(
                std::env::var_os("TOUCHLINE_REQUIRE_NETNS").is_none(),
                "TOUCHLINE_REQUIRE_NETNS is set but {why}"
            );
        }
        Ok((_net, hosts)) => {
            let netdir = dir.path().join("netns");
            std::fs::create_dir_all(&netdir).unwrap();
            let s3_host = hosts.iter().find(|h| h.name == "s3").unwrap();
            let prefix: Vec<&str> = vec!["ip", "netns", "exec", s3_host.ns.as_deref().unwrap()];
            let s3 = s3::start_with(&prefix, &s3_host.ip).expect("moto in its namespace");
            let pg = postgres_on(hosts.iter().find(|h| h.name == "db").unwrap(), &netdir.join("pg"));
            runtime.block_on(async {
                let started = Instant::now();
                while Db::connect(&pg.url).await.is_err() {
                    assert!(
                        started.elapsed() < Duration::from_secs(30),
                        "PostgreSQL did not start in its namespace (see pg.log beside its data)"
                    );
                    tokio::time::sleep(Duration::from_millis(200)).await;
                }
                run_cluster(&hosts, &s3, pg.url.clone(), &netdir, true).await;
            });
            drop(pg);
        }
    }
}

/// Distinct copies (one more newline in `meta/info.json` each) of the TacUMI recording that
/// `touchline simulate` writes, zipped.
fn tacumi_copies(dir: &Path, count: usize) -> Vec<PathBuf> {
    let sim = dir.join("sim");
    let status = Command::new(touchline_bin())
        .args(["simulate", "--out"])
        .arg(&sim)
        .args(["--demos", "4"])
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(status.success());
    let lerobot = sim.join("tacumi/tacumi_demos");
    assert!(lerobot.join("meta/info.json").exists(), "the simulated LeRobot dataset");
    (0..count)
        .map(|k| {
            let copy = dir.join(format!("copy-{k}"));
            support::copy_dir(&lerobot, &copy);
            let info = copy.join("meta/info.json");
            let mut text = std::fs::read_to_string(&info).unwrap();
            text.push_str(&"\n".repeat(k + 1));
            std::fs::write(&info, text).unwrap();
            let zip = dir.join(format!("copy-{k}.zip"));
            support::zip_folder(&copy, &format!("copy-{k}"), &zip);
            zip
        })
        .collect()
}

/// Figures for docs/BENCHMARKS.md: ingest throughput with 1, 2 and 4 workers, and batch
/// stream throughput with 1 and 2 replicas, over S3 (moto) and PostgreSQL on loopback.
/// `TOUCHLINE_BIN=target/release/touchline cargo test --workspace --test cluster -- --ignored --nocapture`
#[test]
#[ignore = "prints the scaling figures (run with a release TOUCHLINE_BIN)"]
fn scaling_figures() {
    let Some(server) = s3::server("scaling_figures") else {
        return;
    };
    if !support::database_kinds().contains(&"postgres") {
        return;
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(4)
        .enable_all()
        .build()
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let uploads = tacumi_copies(dir.path(), 8);
    let bytes: u64 = uploads.iter().map(|u| std::fs::metadata(u).unwrap().len()).sum();
    let hosts = loopback_hosts();
    runtime.block_on(async {
        let mut last = None;
        for workers in [1usize, 2, 4] {
            let run = dir.path().join(format!("ingest-{workers}"));
            std::fs::create_dir_all(&run).unwrap();
            let database = support::fresh_database("postgres", &run).await;
            let location = server.fresh_location();
            let store = Store::builder(&location).with_s3(server.settings()).init_if_missing().open().await.unwrap();
            let cluster = Cluster {
                hosts: &hosts,
                s3: server,
                location: location.display(),
                database: database.clone(),
                dir: &run,
            };
            let db = Db::connect(&database).await.unwrap();
            let token = db.create_token("uploader", Role::Uploader).await.unwrap().token;
            let (_replica, base) = cluster.replica("r1", free_port()).await;
            let _workers: Vec<Proc> = (0..workers)
                .map(|k| cluster.touchline(&hosts[4 + k % 2], &["worker"], &[]))
                .collect();
            let client = Client::new(&base, &token).unwrap();
            let started = Instant::now();
            let mut jobs = Vec::new();
            for upload in &uploads {
                jobs.push(client.upload(upload, None).await.unwrap().job.id);
            }
            for job in &jobs {
                let job = client.wait_job(job, WAIT).await.unwrap();
                assert_eq!(job.state, JobState::Succeeded, "{:?}", job.error);
            }
            let seconds = started.elapsed().as_secs_f64();
            let frames = store.info(None).await.unwrap().frames;
            println!(
                "ingest, {workers} worker(s): {} recordings ({:.1} MB, {frames} frames) in {seconds:.2} s: {:.2} recordings/s, {:.2} MB/s, {:.0} frames/s",
                uploads.len(),
                bytes as f64 / 1e6,
                uploads.len() as f64 / seconds,
                bytes as f64 / 1e6 / seconds,
                frames as f64 / seconds
            );
            last = Some((location, database, token, run));
        }
        // Streams: 4 ranks at once, over 1 replica or spread over 2; the store on S3, then the
        // same recordings in a local store (to tell moto's share of the time).
        let (location, database, _, run) = last.unwrap();
        let db = Db::connect(&database).await.unwrap();
        let token = db.create_token("reader", Role::Reader).await.unwrap().token;
        let local = dir.path().join("local-store");
        Store::builder(&local).init_if_missing().open()
            .await
            .unwrap();
        let status = Command::new(touchline_bin())
            .arg("--store")
            .arg(&local)
            .arg("ingest")
            .args((0..uploads.len()).map(|k| dir.path().join(format!("copy-{k}"))))
            .stderr(Stdio::null())
            .stdout(Stdio::null())
            .status()
            .unwrap();
        assert!(status.success());
        for (label, location) in [
            ("S3 (moto)", location.clone()),
            ("local disk", touchline_store::StoreLocation::Local(local.clone())),
        ] {
        let cluster = Cluster {
            hosts: &hosts,
            s3: server,
            location: location.display(),
            database: database.clone(),
            dir: &run,
        };
        let version = Store::builder(&location).with_s3(server.settings()).open().await.unwrap().latest_version().await.unwrap();
        for replicas in [1usize, 2] {
            let mut running = Vec::new();
            let mut bases = Vec::new();
            for name in ["r1", "r2"].into_iter().take(replicas) {
                let (proc, base) = cluster.replica(name, free_port()).await;
                running.push(proc);
                bases.push(base);
            }
            let spec = PairSpec {
                batch_size: 32,
                image_side: Some(64),
                ..Default::default()
            };
            let world = 4;
            let request = |rank: usize, limit: usize| BatchRequest {
                spec: spec.clone(),
                cursor: Cursor {
                    version: Some(version),
                    rank,
                    world_size: world,
                    limit: Some(limit),
                    ..Cursor::default()
                },
            };
            // Each replica fits the spec's normaliser once (it reads every chunk): not timed.
            for base in &bases {
                let client = Client::new(base, &token).unwrap();
                client.batch_bytes(&request(0, 1)).await.unwrap().bytes().await.unwrap();
            }
            let started = Instant::now();
            let streams = (0..world).map(|rank| {
                let client = Client::new(&bases[rank % bases.len()], &token).unwrap();
                let request = request(rank, 40);
                async move {
                    let bytes = client.batch_bytes(&request).await.unwrap().bytes().await.unwrap();
                    let rows: usize = support::decode(&bytes).iter().map(|b| b.num_rows()).sum();
                    (rows, bytes.len())
                }
            });
            let done = futures::future::join_all(streams).await;
            let seconds = started.elapsed().as_secs_f64();
            let rows: usize = done.iter().map(|d| d.0).sum();
            let bytes: usize = done.iter().map(|d| d.1).sum();
            println!(
                "stream from {label}, {replicas} replica(s), {world} ranks at once: {rows} samples in {seconds:.2} s: {:.0} samples/s, {:.0} MB/s of Arrow IPC",
                rows as f64 / seconds,
                bytes as f64 / 1e6 / seconds
            );
        }
        }
    });
}
