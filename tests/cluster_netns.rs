//! A real cluster on one machine: network namespaces as hosts. PostgreSQL, an S3 server
//! (s3s-fs, which checks every request's signature) and `la3d serve` run on one namespace
//! ("hub"), three `la3d work` processes on three others, each joined to the hub by a veth
//! link to the coordinator and one to the bucket (an object store is a service apart,
//! reached by a path of its own), and the test itself talks to the hub over a link of its
//! own. The dataset lives only in the bucket (its local copy is renamed away before it is
//! submitted): the coordinator reads its COCO file there, the workers its images and
//! artifacts, each into a cache of its own, and the scene jobs compute metric depth with an
//! ONNX model and write it to a scene cache in the bucket, which the image's object jobs
//! read back on whichever worker takes them. No folder is shared between the hosts' work.
//!
//! While the dataset is labelled, one worker's link is cut for longer than a lease (its job
//! goes to another worker; its late result is refused with 409 and never applied), another
//! worker's link to the coordinator is impaired (latency and loss), and everything
//! heals: every object is exported exactly once and the export equals `la3d label`'s on the
//! local copy. Every connection to the coordinator is HTTPS with a CA of the test's own,
//! and every client shows a certificate it signed (`--tls-client-ca`).
//!
//! Nothing it asserts depends on which worker wins a race: the worker on the bad link runs
//! alone until it has finished a job, and the cut worker is cut while it holds a job that
//! sleeps (a `noop` only it takes) and is healed only after that job has ended, so its late
//! result is always posted into the partition. `LA3D_NETNS_NO_NETEM=1` forces the impairment
//! used where the kernel has no `sch_netem`, to test that path on a kernel that has it.
//!
//! It needs root (namespaces, links, a PostgreSQL server started as `postgres`), so it is
//! `#[ignore]`d in the workspace run and run on its own by `scripts/test`, which prints its
//! output: `SKIPPED: ...` with the reason when the machine does not allow it.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
use la3d_testkit::{wait_for, without_timings};

use std::collections::BTreeSet;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{ChildStdout, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use la3d_api::{Client, DatasetState, SubmitDataset};
use la3d_store::{JobKind, JobState, Reports, SqlStore};
use la3d_testkit::process::{hold_job, jobs_in, Proc};
use la3d_testkit::s3::{S3sFs, S3S_ACCESS_KEY, S3S_SECRET_KEY};
use la3d_testkit::tls::TestCa;
use la3d_testkit::{synth_into, temp_dir};
use serde_json::Value;

const ADMIN: &str = "cluster-admin-token";
const WORKER: &str = "cluster-worker-token";
const PORT: u16 = 8080;
/// The hub's S3 server.
const S3_PORT: u16 = 9000;
const BUCKET: &str = "la3d";
/// The models configuration the coordinator and the workers know, by this name.
const MODELS: &str = "onnx-depth";
const LEASE_SECONDS: u64 = 2;
/// How long the cut worker's held job sleeps: longer than the test takes to see it running.
const HOLD: Duration = Duration::from_secs(3);

fn la3d() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_la3d"))
}

/// Runs `ip ARGS`, returning its stderr on failure.
fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("ip: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

fn must(args: &[&str]) {
    if let Err(e) = ip(args) {
        panic!("{e}");
    }
}

/// The namespaces and links of one test run, removed when dropped (a namespace's removal
/// takes its links with it).
struct Hosts {
    hub: String,
    workers: Vec<String>,
    /// The root namespace's end of the test's link to the hub.
    uplink: String,
}

impl Hosts {
    fn create(tag: &str) -> Result<Self, String> {
        let hub = format!("{tag}-hub");
        let workers: Vec<String> = (1..=3).map(|k| format!("{tag}-w{k}")).collect();
        let uplink = format!("{tag}u");
        // Whatever a killed run of this test left behind, under any tag.
        sweep_leftovers();
        let _ = ip(&["link", "del", &uplink]);
        ip(&["netns", "add", &hub])?;
        let hosts = Self {
            hub,
            workers,
            uplink,
        };
        for ns in &hosts.workers {
            ip(&["netns", "add", ns])?;
        }
        for ns in std::iter::once(&hosts.hub).chain(&hosts.workers) {
            ip(&["-n", ns, "link", "set", "lo", "up"])?;
        }
        // The test's link: 10.201.0.1 here, 10.201.0.2 on the hub.
        ip(&[
            "link",
            "add",
            &hosts.uplink,
            "type",
            "veth",
            "peer",
            "name",
            "test0",
            "netns",
            &hosts.hub,
        ])?;
        ip(&["addr", "add", "10.201.0.1/24", "dev", &hosts.uplink])?;
        ip(&["link", "set", &hosts.uplink, "up"])?;
        ip(&[
            "-n",
            &hosts.hub,
            "addr",
            "add",
            "10.201.0.2/24",
            "dev",
            "test0",
        ])?;
        ip(&["-n", &hosts.hub, "link", "set", "dev", "test0", "up"])?;
        // Worker k: 10.201.k.1 on the hub (link wk), 10.201.k.2 on the worker (eth0).
        for (i, ns) in hosts.workers.iter().enumerate() {
            let k = i + 1;
            let hub_end = format!("w{k}");
            ip(&[
                "-n", &hosts.hub, "link", "add", &hub_end, "type", "veth", "peer", "name", "eth0",
                "netns", ns,
            ])?;
            ip(&[
                "-n",
                &hosts.hub,
                "addr",
                "add",
                &format!("10.201.{k}.1/24"),
                "dev",
                &hub_end,
            ])?;
            ip(&["-n", &hosts.hub, "link", "set", &hub_end, "up"])?;
            ip(&[
                "-n",
                ns,
                "addr",
                "add",
                &format!("10.201.{k}.2/24"),
                "dev",
                "eth0",
            ])?;
            ip(&["-n", ns, "link", "set", "eth0", "up"])?;
            // The bucket's link: 10.202.k.1 on the hub (sk), 10.202.k.2 on the worker
            // (eth1). An object store is a service apart from the coordinator, reached
            // by its own path: the cut and the impairment are of the worker's link to the
            // coordinator (the bucket's own faults are tests/service.rs's).
            let store_end = format!("s{k}");
            ip(&[
                "-n", &hosts.hub, "link", "add", &store_end, "type", "veth", "peer", "name",
                "eth1", "netns", ns,
            ])?;
            ip(&[
                "-n",
                &hosts.hub,
                "addr",
                "add",
                &format!("10.202.{k}.1/24"),
                "dev",
                &store_end,
            ])?;
            ip(&["-n", &hosts.hub, "link", "set", &store_end, "up"])?;
            ip(&[
                "-n",
                ns,
                "addr",
                "add",
                &format!("10.202.{k}.2/24"),
                "dev",
                "eth1",
            ])?;
            ip(&["-n", ns, "link", "set", "eth1", "up"])?;
        }
        Ok(hosts)
    }

    /// A command run on `ns`.
    fn on(ns: &str, program: &Path) -> Command {
        let mut cmd = Command::new("ip");
        cmd.args(["netns", "exec", ns]).arg(program);
        cmd
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for ns in std::iter::once(&self.hub).chain(&self.workers) {
            remove_namespace(ns);
        }
        let _ = ip(&["link", "del", &self.uplink]);
    }
}

/// Kills every process on `ns`, then deletes it. A process keeps its namespace alive after
/// `ip netns del`, out of any listing: a coordinator left so would run on for good.
fn remove_namespace(ns: &str) {
    for _ in 0..50 {
        let pids = Command::new("ip")
            .args(["netns", "pids", ns])
            .output()
            .map(|o| String::from_utf8_lossy(&o.stdout).into_owned())
            .unwrap_or_default();
        let pids: Vec<&str> = pids.split_whitespace().collect();
        if pids.is_empty() {
            break;
        }
        let _ = Command::new("kill").arg("-KILL").args(&pids).status();
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = ip(&["netns", "del", ns]);
}

/// The namespaces and uplinks of earlier runs of this test (`l3dN-hub`, `l3dN-wK`, `l3dNu`).
fn sweep_leftovers() {
    let ours = |name: &str| {
        name.strip_prefix("l3d").is_some_and(|rest| {
            let digits = rest.chars().take_while(char::is_ascii_digit).count();
            digits > 0
                && matches!(
                    &rest[digits..],
                    "-hub" | "-w1" | "-w2" | "-w3" | "-probe" | "u"
                )
        })
    };
    let listed = Command::new("ip")
        .args(["netns", "list"])
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).into_owned())
        .unwrap_or_default();
    for ns in listed.lines().filter_map(|l| l.split_whitespace().next()) {
        if ours(ns) {
            remove_namespace(ns);
        }
    }
    let links = Command::new("ip")
        .args(["-o", "link", "show"])
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).into_owned())
        .unwrap_or_default();
    for name in links
        .lines()
        .filter_map(|l| l.split(':').nth(1))
        .map(|n| n.trim().split('@').next().unwrap_or(""))
    {
        if ours(name) {
            let _ = ip(&["link", "del", name]);
        }
    }
}

/// Why this machine cannot run the test, if it cannot.
fn unavailable(tag: &str) -> Option<String> {
    let uid = Command::new("id").arg("-u").output().ok()?;
    if String::from_utf8_lossy(&uid.stdout).trim() != "0" {
        return Some("not root: network namespaces need CAP_NET_ADMIN".into());
    }
    for tool in ["initdb", "pg_ctl", "runuser"] {
        let found = Command::new("sh")
            .args(["-c", &format!("command -v {tool}")])
            .stdout(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        if !found {
            return Some(format!("{tool} is not on the PATH"));
        }
    }
    let probe = format!("{tag}-probe");
    let _ = ip(&["netns", "del", &probe]);
    if let Err(e) = ip(&["netns", "add", &probe]) {
        return Some(format!("cannot make a network namespace: {e}"));
    }
    let _ = ip(&["netns", "del", &probe]);
    None
}

/// A PostgreSQL server on the hub, listening on its loopback and on its link to the test.
struct Postgres {
    hub: String,
    dir: PathBuf,
}

impl Postgres {
    fn start(hub: &str, dir: &Path) -> Self {
        std::fs::create_dir_all(dir).unwrap();
        let chown = Command::new("chown")
            .args(["-R", "postgres"])
            .arg(dir)
            .status()
            .unwrap();
        assert!(chown.success());
        let data = dir.join("data");
        let initdb = Command::new("runuser")
            .args([
                "-u",
                "postgres",
                "--",
                "initdb",
                "-U",
                "la3d",
                "--auth=trust",
            ])
            .args(["-E", "UTF8", "--no-instructions", "-D"])
            .arg(&data)
            .stdout(Stdio::null())
            .status()
            .unwrap();
        assert!(initdb.success());
        let mut hba = std::fs::OpenOptions::new()
            .append(true)
            .open(data.join("pg_hba.conf"))
            .unwrap();
        std::io::Write::write_all(&mut hba, b"host all all 10.201.0.0/16 trust\n").unwrap();
        let options = format!(
            "-p 5432 -k {} -c listen_addresses=127.0.0.1,10.201.0.2 -c max_connections=200 \
             -c fsync=off -c synchronous_commit=off",
            dir.display()
        );
        let started = Command::new("ip")
            .args(["netns", "exec", hub, "runuser", "-u", "postgres", "--"])
            .args(["pg_ctl", "-w", "-D"])
            .arg(&data)
            .arg("-l")
            .arg(dir.join("server.log"))
            .args(["-o", &options, "start"])
            .stdout(Stdio::null())
            .status()
            .unwrap();
        assert!(started.success(), "PostgreSQL did not start on the hub");
        Self {
            hub: hub.to_string(),
            dir: dir.to_path_buf(),
        }
    }
}

impl Drop for Postgres {
    fn drop(&mut self) {
        let _ = Command::new("ip")
            .args([
                "netns", "exec", &self.hub, "runuser", "-u", "postgres", "--",
            ])
            .args(["pg_ctl", "-m", "immediate", "-D"])
            .arg(self.dir.join("data"))
            .arg("stop")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
    }
}

/// Starts a process, its stderr into `log`, and returns it with the first line it prints
/// and the rest of its output to come.
fn start(mut cmd: Command, log: &Path) -> (Proc, String, BufReader<ChildStdout>) {
    let mut child = Proc(
        cmd.stdout(Stdio::piped())
            .stderr(std::fs::File::create(log).unwrap())
            .spawn()
            .unwrap(),
    );
    let mut out = BufReader::new(child.0.stdout.take().unwrap());
    let mut line = String::new();
    out.read_line(&mut line).unwrap();
    (child, line.trim().to_string(), out)
}

/// `la3d work` on worker host `k` (1-based), taking `kinds`, over HTTPS with the test's CA
/// and a client certificate.
fn start_worker(hosts: &Hosts, k: usize, kinds: &str, dir: &Path) -> Worker {
    let ca = TestCa::at(&dir.join("ca"));
    let mut cmd = Hosts::on(&hosts.workers[k - 1], &la3d());
    cmd.args([
        "work",
        "--coordinator",
        &format!("https://10.201.{k}.1:{PORT}"),
    ])
    .arg("--ca-cert")
    .arg(&ca.ca)
    .arg("--client-cert")
    .arg(&ca.client_cert)
    .arg("--client-key")
    .arg(&ca.client_key)
    .args(["--token", WORKER, "--slots", "2", "--grace-seconds", "5"])
    .args(["--kinds", kinds])
    .arg("--models")
    .arg(format!("{MODELS}={}", dir.join("models.toml").display()))
    .arg("--object-cache-dir")
    .arg(dir.join(format!("object-cache-{k}")));
    s3_env(&mut cmd, &format!("10.202.{k}.1"));
    let log = dir.join(format!("worker{k}.log"));
    let (child, line, out) = start(cmd, &log);
    let id = line.strip_prefix("worker ").unwrap_or(&line).to_string();
    Worker {
        child,
        id,
        out,
        log,
    }
}

/// The hub's S3 server as `host` reaches it, and the keys it takes.
fn s3_env(cmd: &mut Command, host: &str) {
    cmd.env("AWS_ENDPOINT", format!("http://{host}:{S3_PORT}"))
        .env("AWS_ALLOW_HTTP", "true")
        .env("AWS_ACCESS_KEY_ID", S3S_ACCESS_KEY)
        .env("AWS_SECRET_ACCESS_KEY", S3S_SECRET_KEY)
        .env("AWS_REGION", "us-east-1");
}

/// The data plane of the test itself, reaching the hub's S3 server over its own link.
fn test_plane() -> la3d_data::DataPlane {
    la3d_data::DataPlane::new(None)
        .unwrap()
        .with_s3_options(vec![
            (
                "aws_endpoint".into(),
                format!("http://10.201.0.2:{S3_PORT}"),
            ),
            ("aws_allow_http".into(), "true".into()),
            ("aws_access_key_id".into(), S3S_ACCESS_KEY.into()),
            ("aws_secret_access_key".into(), S3S_SECRET_KEY.into()),
            ("aws_region".into(), "us-east-1".into()),
        ])
}

/// Every file under `dir` put as an object under `prefix` (signed, as any S3 client puts
/// it), on a thread of its own: the data plane blocks on a runtime of its own.
fn upload(dir: &Path, prefix: &str) -> usize {
    let (dir, prefix) = (dir.to_path_buf(), prefix.to_string());
    std::thread::spawn(move || {
        let plane = test_plane();
        let files = la3d_testkit::s3::files_under(&dir);
        for (key, path) in &files {
            plane
                .write(&format!("{prefix}/{key}"), std::fs::read(path).unwrap())
                .unwrap();
        }
        files.len()
    })
    .join()
    .unwrap()
}

/// Whether each of `urls` is an object of the bucket.
fn in_bucket(urls: Vec<String>) -> Vec<bool> {
    std::thread::spawn(move || {
        let plane = test_plane();
        urls.iter().map(|u| plane.exists(u).unwrap()).collect()
    })
    .join()
    .unwrap()
}

struct Worker {
    child: Proc,
    id: String,
    out: BufReader<ChildStdout>,
    log: PathBuf,
}

async fn counter(store: &SqlStore, name: &str) -> i64 {
    store
        .counters()
        .await
        .unwrap()
        .into_iter()
        .find(|(n, _)| n == name)
        .map_or(0, |(_, v)| v)
}

/// The worker's closing line: how many jobs it completed and how many results were lost.
fn tally(out: &mut BufReader<ChildStdout>) -> (u64, u64) {
    let mut rest = String::new();
    let _ = out.read_to_string(&mut rest);
    // "worker ID: N completed, N failed, N lost, N cancelled, N handed back"
    let count = |what: &str| {
        rest.split(',')
            .find_map(|part| {
                let part = part.trim();
                let n = part.strip_suffix(what)?.trim();
                n.rsplit(' ').next()?.parse().ok()
            })
            .unwrap_or_else(|| panic!("no `{what}` in the worker's output: {rest}"))
    };
    (count("completed"), count("lost"))
}

/// The contract's typed client, and the metrics text beside it.
struct Api {
    client: Client,
    http: reqwest::Client,
    base: String,
}

impl Api {
    async fn metric(&self, name: &str) -> f64 {
        let text = self
            .http
            .get(format!("{}/metrics", self.base))
            .bearer_auth(ADMIN)
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap();
        text.lines()
            .filter(|l| l.starts_with(name))
            .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
            .sum()
    }
}

/// How the second worker's link is made worse: `tc netem` where the kernel has it, else
/// the shaping and loss this kernel does have.
enum Impairment {
    Netem,
    /// A token bucket (rate-limited, so every packet waits its turn) and a link that drops
    /// for 150 ms of every second (real packet loss, in bursts); stopped by the flag.
    ShapedAndFlapping(Arc<AtomicBool>, std::thread::JoinHandle<()>),
}

fn impair(hub: &str, worker_ns: &str, hub_end: &str) -> Impairment {
    let forced = std::env::var_os("LA3D_NETNS_NO_NETEM").is_some_and(|v| v != "0");
    let netem = !forced
        && [(hub, hub_end), (worker_ns, "eth0")]
            .iter()
            .all(|(ns, dev)| {
                ip(&["-n", ns, "link", "set", dev, "up"]).is_ok()
                    && Command::new("tc")
                        .args(["-n", ns, "qdisc", "add", "dev", dev, "root", "netem"])
                        .args(["delay", "60ms", "20ms", "loss", "5%"])
                        .output()
                        .is_ok_and(|o| o.status.success())
            });
    if netem {
        println!("impairment: tc netem delay 60ms ±20ms, loss 5% both ways on {worker_ns}");
        return Impairment::Netem;
    }
    let why = if forced {
        "LA3D_NETNS_NO_NETEM is set"
    } else {
        "this kernel has no sch_netem (`tc qdisc add ... netem`: \"Specified qdisc kind is \
         unknown\")"
    };
    println!(
        "impairment: {why}, so {worker_ns}'s link gets the kernel's token bucket filter \
         (1 Mbit/s, both ways) and drops for 150 ms of every second instead"
    );
    for (ns, dev) in [(hub, hub_end), (worker_ns, "eth0")] {
        let _ = Command::new("tc")
            .args(["-n", ns, "qdisc", "del", "dev", dev, "root"])
            .output();
        let shaped = Command::new("tc")
            .args(["-n", ns, "qdisc", "add", "dev", dev, "root", "tbf"])
            .args(["rate", "1mbit", "burst", "1600", "latency", "2s"])
            .output()
            .unwrap();
        assert!(
            shaped.status.success(),
            "tc tbf: {}",
            String::from_utf8_lossy(&shaped.stderr)
        );
    }
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let (hub, dev) = (hub.to_string(), hub_end.to_string());
    let flapper = std::thread::spawn(move || {
        while !flag.load(Ordering::Relaxed) {
            let _ = ip(&["-n", &hub, "link", "set", &dev, "down"]);
            std::thread::sleep(Duration::from_millis(150));
            let _ = ip(&["-n", &hub, "link", "set", &dev, "up"]);
            std::thread::sleep(Duration::from_millis(850));
        }
    });
    Impairment::ShapedAndFlapping(stop, flapper)
}

fn heal_impairment(impairment: Impairment, hub: &str, worker_ns: &str, hub_end: &str) {
    if let Impairment::ShapedAndFlapping(stop, flapper) = impairment {
        stop.store(true, Ordering::Relaxed);
        let _ = flapper.join();
    }
    for (ns, dev) in [(hub, hub_end), (worker_ns, "eth0")] {
        let _ = Command::new("tc")
            .args(["-n", ns, "qdisc", "del", "dev", dev, "root"])
            .output();
        must(&["-n", ns, "link", "set", dev, "up"]);
    }
}

/// Median seconds, over `n` tries from `ns`, to fetch `url` (the API document, some tens of
/// kilobytes: what a result or a claim costs on a slow link).
/// Seconds of one GET over HTTPS from host `ns` (the test's CA and client certificate),
/// median of `n`.
fn fetch_seconds(ns: &str, url: &str, ca: &TestCa, n: usize) -> f64 {
    let script = "import ssl, sys, time, urllib.request as u\n\
                  c = ssl.create_default_context(cafile=sys.argv[2])\n\
                  c.load_cert_chain(sys.argv[3], sys.argv[4])\n\
                  t = time.monotonic(); u.urlopen(sys.argv[1], timeout=30, context=c).read()\n\
                  print(time.monotonic() - t)";
    let mut times: Vec<f64> = (0..n)
        .map(|_| {
            let out = Hosts::on(ns, Path::new("python3"))
                .args(["-c", script, url])
                .arg(&ca.ca)
                .arg(&ca.client_cert)
                .arg(&ca.client_key)
                .output()
                .unwrap();
            String::from_utf8_lossy(&out.stdout)
                .trim()
                .parse()
                .unwrap_or(f64::INFINITY)
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[n / 2]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "needs root: run by scripts/test on its own (cargo test --test cluster_netns -- --ignored)"]
async fn a_cluster_of_namespaces_survives_a_partition_past_the_lease_and_a_bad_link() {
    let tag = format!("l3d{}", std::process::id() % 100_000);
    if let Some(why) = unavailable(&tag) {
        println!("SKIPPED: the multi-host cluster test cannot run here: {why}");
        return;
    }
    // Both skip only when told to (LA3D_SKIP_S3=1, LA3D_SKIP_ONNX=1); else they are there.
    let (Some(s3s_fs), Some(onnx)) = (S3sFs::binary(), la3d_testkit::onnx_setup()) else {
        println!("SKIPPED: the multi-host cluster test needs s3s-fs and ONNX Runtime");
        return;
    };
    let hosts = Hosts::create(&tag).unwrap_or_else(|e| panic!("setting up the hosts: {e}"));
    let dir = temp_dir("netns");
    std::fs::set_permissions(&dir, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    let data = dir.join("data");
    synth_into(&data, 30, 17, la3d_synth::Profile::Realistic);
    // Metric depth from an ONNX model (a linear function of the pixels, in metres): the
    // scene jobs compute it and keep it in the scene cache for the object jobs.
    let models = dir.join("models.toml");
    std::fs::write(
        &models,
        format!(
            "onnxruntime = \"{}\"\n[metric_depth]\nbackend = \"onnx\"\nmodel = \"{}\"\n\
             input = \"image\"\noutput = \"depth\"\noutput_kind = \"depth\"\n\
             scale = 0.00392156862745098\nmean = [0.0, 0.0, 0.0]\nstd = [1.0, 1.0, 1.0]\n",
            onnx.library.display(),
            onnx.models.join("depth.onnx").display()
        ),
    )
    .unwrap();
    // What `la3d label` makes of the local copy, before that copy goes.
    let out = dir.join("label.json");
    let labelled = Command::new(la3d())
        .arg("label")
        .arg("--coco")
        .arg(data.join("instances.json"))
        .arg("--images")
        .arg(data.join("images"))
        .arg("--artifacts")
        .arg(data.join("artifacts"))
        .arg("--models")
        .arg(&models)
        .arg("--scene-cache")
        .arg(dir.join("label-scenes"))
        .arg("--out")
        .arg(&out)
        .args(["--quiet", "--workers", "2"])
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(labelled.success());
    let labelled: Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();

    let _postgres = Postgres::start(&hosts.hub, &dir.join("pg"));
    // The bucket: s3s-fs on the hub, reached by every host over its own link.
    std::fs::create_dir_all(dir.join("s3").join(BUCKET)).unwrap();
    let mut s3 = Hosts::on(&hosts.hub, &s3s_fs);
    s3.args(["--host", "0.0.0.0", "--port", &S3_PORT.to_string()])
        .args([
            "--access-key",
            S3S_ACCESS_KEY,
            "--secret-key",
            S3S_SECRET_KEY,
        ])
        .arg(dir.join("s3"))
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.join("s3.log")).unwrap());
    let _s3 = Proc(s3.spawn().unwrap());
    let listening = Instant::now();
    while std::net::TcpStream::connect(("10.201.0.2", S3_PORT)).is_err() {
        assert!(
            listening.elapsed() < Duration::from_secs(30),
            "s3s-fs did not listen on the hub within 30 s"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let prefix = format!("s3://{BUCKET}/netns-30");
    let uploaded = upload(&data, &prefix);
    // From here on no process can read the dataset from disk.
    let gone = dir.join("gone");
    std::fs::rename(&data, &gone).unwrap();
    // HTTPS throughout, with client certificates: the coordinator's certificate names the
    // hub's address on every link.
    let ca = TestCa::create(
        &dir.join("ca"),
        &["10.201.0.2", "10.201.1.1", "10.201.2.1", "10.201.3.1"],
    );

    let mut serve = Hosts::on(&hosts.hub, &la3d());
    serve
        .args(["serve", "--db", "postgres://la3d@127.0.0.1:5432/postgres"])
        .args([
            "--listen",
            &format!("0.0.0.0:{PORT}"),
            "--data-root",
            &prefix,
        ])
        .arg("--models")
        .arg(format!("{MODELS}={}", models.display()))
        .args(["--admin-token", ADMIN, "--worker-token", WORKER])
        .args(["--lease-seconds", &LEASE_SECONDS.to_string()])
        .args(["--retry-base-ms", "50"])
        .arg("--tls-cert")
        .arg(&ca.server_cert)
        .arg("--tls-key")
        .arg(&ca.server_key)
        .arg("--tls-client-ca")
        .arg(&ca.ca);
    s3_env(&mut serve, "127.0.0.1");
    let (mut server, line, _) = start(serve, &dir.join("serve.log"));
    assert!(line.starts_with("listening on https://"), "{line}");
    let base = format!("https://10.201.0.2:{PORT}");
    let read = TestCa::read;
    let identity = ca.client_identity();
    let tls = la3d_api::client::ClientTls {
        ca_pem: Some(read(&ca.ca)),
        identity_pem: Some(identity.clone()),
    };
    let api = Api {
        client: Client::with_tls(&base, Some(ADMIN.into()), Duration::from_secs(30), &tls).unwrap(),
        http: reqwest::Client::builder()
            .timeout(Duration::from_secs(30))
            .tls_certs_only(reqwest::Certificate::from_pem_bundle(&read(&ca.ca)).unwrap())
            .identity(reqwest::Identity::from_pem(&identity).unwrap())
            .build()
            .unwrap(),
        base,
    };
    // The store itself, over the test's link: the queue's state as it is, not as a cached
    // progress report has it.
    let store = SqlStore::connect("postgres://la3d@10.201.0.2:5432/postgres")
        .await
        .unwrap();

    // The impaired link's cost, measured before any work runs.
    let clean = fetch_seconds(
        &hosts.workers[2],
        &format!("https://10.201.3.1:{PORT}/v1/openapi.json"),
        &ca,
        5,
    );
    let impairment = impair(&hosts.hub, &hosts.workers[1], "w2");
    let impaired = fetch_seconds(
        &hosts.workers[1],
        &format!("https://10.201.2.1:{PORT}/v1/openapi.json"),
        &ca,
        5,
    );
    println!(
        "GET /v1/openapi.json, median of 5: {:.0} ms on a clean link, {:.0} ms on the impaired one",
        clean * 1e3,
        impaired * 1e3
    );

    let id = api
        .client
        .submit(&SubmitDataset {
            artifacts: Some(format!("{prefix}/artifacts")),
            scene_cache: Some(format!("{prefix}/scenes")),
            models: Some(MODELS.into()),
            ..SubmitDataset::new(
                "netns-30",
                format!("{prefix}/instances.json"),
                format!("{prefix}/images"),
            )
        })
        .await
        .unwrap()
        .id;

    // The worker on the bad link runs alone until the store has a result from it (a job
    // succeeded, or a late result refused): a healthy worker started beside it could take
    // every job before its first claim gets through.
    let started = Instant::now();
    let mut workers = vec![start_worker(&hosts, 2, "scene,object", &dir)];
    wait_for(
        "the worker on the bad link to post a result",
        Duration::from_secs(180),
        || async {
            jobs_in(&store, JobKind::Scene, JobState::Succeeded).await
                + jobs_in(&store, JobKind::Object, JobState::Succeeded).await
                + counter(&store, "stale_results").await
                >= 1
        },
    )
    .await;
    println!(
        "the worker on the bad link posted its first result {:.1} s after it started",
        started.elapsed().as_secs_f64()
    );

    // The worker to be cut takes the `noop` kind as well; a held job that sleeps is waiting
    // for it, so it holds a lease for HOLD whatever the other workers do. It is cut once the
    // store shows that job running, and healed after four leases and after the job has
    // surely ended: its result is then posted into the partition and comes back late.
    workers.insert(0, start_worker(&hosts, 1, "scene,object,noop", &dir));
    let victim = workers[0].id.clone();
    let mut held = 0;
    let (cut, seen_running) = loop {
        held += 1;
        assert!(
            held <= 5,
            "the first worker never held the long job at the cut"
        );
        let done = jobs_in(&store, JobKind::Noop, JobState::Succeeded).await;
        hold_job(&store, &format!("hold-{held}"), HOLD).await;
        wait_for(
            "the first worker to hold the long job",
            Duration::from_secs(60),
            || async {
                jobs_in(&store, JobKind::Noop, JobState::Running).await == 1
                    || jobs_in(&store, JobKind::Noop, JobState::Succeeded).await > done
            },
        )
        .await;
        let seen = Instant::now();
        must(&["-n", &hosts.hub, "link", "set", "w1", "down"]);
        let cut = Instant::now();
        // Only the first worker takes noops, and nothing it sends crosses the cut link.
        if jobs_in(&store, JobKind::Noop, JobState::Running).await == 1 {
            break (cut, seen);
        }
        // The job ended before it was seen running (a stall longer than HOLD): again.
        must(&["-n", &hosts.hub, "link", "set", "w1", "up"]);
    };
    let held_at_cut = api.client.workers().await.unwrap();
    // The third worker comes now, and takes the cut worker's jobs once they are reaped.
    workers.push(start_worker(&hosts, 3, "scene,object,noop", &dir));
    wait_for(
        "the cut worker's leases to be reaped",
        Duration::from_secs(30),
        || async {
            api.client
                .workers()
                .await
                .is_ok_and(|l| l.workers.iter().all(|w| w.id != victim || w.running == 0))
        },
    )
    .await;
    let heal_at = (cut + Duration::from_secs(4 * LEASE_SECONDS))
        .max(seen_running + HOLD + Duration::from_secs(2));
    tokio::time::sleep(heal_at.saturating_duration_since(Instant::now())).await;
    must(&["-n", &hosts.hub, "link", "set", "w1", "up"]);
    println!(
        "partitioned {} for {:.1} s (lease {LEASE_SECONDS} s) while it held a job of {:.0} s; \
         workers at the cut: {:?}",
        hosts.workers[0],
        cut.elapsed().as_secs_f64(),
        HOLD.as_secs_f64(),
        held_at_cut
            .workers
            .iter()
            .map(|w| (w.id.as_str(), w.running))
            .collect::<Vec<_>>()
    );

    // The cut worker's late result comes back after the heal and is refused.
    wait_for(
        "the cut worker's late result to be refused",
        Duration::from_secs(90),
        || async {
            std::fs::read_to_string(&workers[0].log)
                .is_ok_and(|log| log.contains("lease lost, result discarded"))
        },
    )
    .await;
    wait_for(
        "the dataset and the held jobs to finish",
        Duration::from_secs(300),
        || async {
            api.client
                .progress(id)
                .await
                .is_ok_and(|p| p.state == DatasetState::Done)
                && jobs_in(&store, JobKind::Noop, JobState::Succeeded).await == held
        },
    )
    .await;
    heal_impairment(impairment, &hosts.hub, &hosts.workers[1], "w2");
    let mut tallies = Vec::new();
    for w in &mut workers {
        w.child.terminate();
        tallies.push(tally(&mut w.out));
    }
    println!("workers' (completed, lost) jobs: {tallies:?}");
    assert!(
        tallies[0].1 >= 1,
        "the cut worker was told its result came too late"
    );
    // The bad link's round trips can outlast the 2 s lease (TCP's retransmission backoff
    // across the link's drops), so what holds every time is that the worker finished a job
    // over it (completed, or refused as late: its first result was in the store before any
    // other worker started) and that whatever it loses is refused, never applied (checked
    // below: one result per job).
    assert!(
        tallies[1].0 + tallies[1].1 >= 1,
        "the worker on the bad link finished a job"
    );
    assert!(counter(&store, "stale_results").await >= 1);

    let progress = api.client.progress(id).await.unwrap();
    assert!(progress.failed.is_empty(), "{progress:?}");
    let exported: Value =
        serde_json::from_slice(&api.client.export_bytes(id).await.unwrap()).unwrap();
    let unlabelled = api.client.unlabelled(id).await.unwrap();
    let mut accounted: Vec<i64> = exported["annotations"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["coco_annotation_id"].as_i64().unwrap())
        .chain(unlabelled.objects.iter().map(|o| o.annotation_id))
        .collect();
    accounted.sort_unstable();
    let coco: Value =
        serde_json::from_slice(&std::fs::read(gone.join("instances.json")).unwrap()).unwrap();
    let all: Vec<i64> = coco["annotations"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["id"].as_i64().unwrap())
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    assert_eq!(accounted, all, "every object exactly once");

    // One succeeded result per job: the refused one was never applied.
    let mut jobs = BTreeSet::new();
    for kind in [JobKind::Scene, JobKind::Object] {
        for r in store.results_page(id, kind, 0, 100_000).await.unwrap() {
            assert!(jobs.insert(r.job_id), "job {} has two results", r.job_id);
        }
    }
    let total: i64 = progress.jobs.values().flat_map(|s| s.values()).sum();
    assert_eq!(jobs.len() as i64, total);

    // Each image's depth, computed by whichever worker ran its scene, is in the bucket's
    // scene cache, where its objects' workers read it.
    let scenes: Vec<String> = coco["images"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| {
            let file = Path::new(i["file_name"].as_str().unwrap());
            format!(
                "{prefix}/scenes/{}/{}",
                file.file_stem().unwrap().to_string_lossy(),
                la3d_pipeline::jobs::SCENE_DEPTH_FILE
            )
        })
        .collect();
    let count = scenes.len();
    assert_eq!(in_bucket(scenes), vec![true; count]);
    assert_eq!(without_timings(exported), without_timings(labelled));
    println!(
        "exported {} boxes, each object once, from {uploaded} objects in the bucket and {count} \
         scenes written there; stale results refused: {}, leases reaped: {}",
        progress.boxes,
        api.metric("la3d_stale_results_total").await,
        api.metric("la3d_lease_expiries_total").await
    );
    server.terminate();
    drop(hosts);
    let _ = std::fs::remove_dir_all(&dir);
}
