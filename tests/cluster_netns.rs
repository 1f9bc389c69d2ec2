//! A real cluster on one machine: network namespaces as hosts. PostgreSQL and `la3d serve`
//! run on one namespace ("hub"), three `la3d work` processes on three others, each joined to
//! the hub by its own veth link, and the test itself talks to the hub over a fourth link.
//! While a synthetic dataset is labelled, one worker's link is cut for longer than a lease
//! (its job goes to another worker; its late result is refused with 409 and never applied),
//! another worker's link is impaired (latency and loss), and everything heals: every object
//! is exported exactly once and the export equals `la3d label`'s.
//!
//! It needs root (namespaces, links, a PostgreSQL server started as `postgres`), so it is
//! `#[ignore]`d in the workspace run and run on its own by `scripts/test`, which prints its
//! output: `SKIPPED: ...` with the reason when the machine does not allow it.

use std::collections::BTreeSet;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use la3d_api::{Client, DatasetState, SubmitDataset};
use la3d_store::{JobKind, Reports, SqlStore};
use la3d_testkit::{synth_into, temp_dir};
use serde_json::Value;

const ADMIN: &str = "cluster-admin-token";
const WORKER: &str = "cluster-worker-token";
const PORT: u16 = 8080;
const LEASE_SECONDS: u64 = 2;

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
        // Whatever a killed run left behind.
        for ns in std::iter::once(&hub).chain(&workers) {
            let _ = ip(&["netns", "del", ns]);
        }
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
            let _ = ip(&["netns", "del", ns]);
        }
        let _ = ip(&["link", "del", &self.uplink]);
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
fn start(mut cmd: Command, log: &Path) -> (Child, String, BufReader<ChildStdout>) {
    let mut child = cmd
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(log).unwrap())
        .spawn()
        .unwrap();
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    out.read_line(&mut line).unwrap();
    (child, line.trim().to_string(), out)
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

fn terminate(child: &mut Child) {
    let _ = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status();
    let _ = child.wait();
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

async fn wait_for<F, Fut>(what: &str, timeout: Duration, mut ready: F)
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    let started = Instant::now();
    while !ready().await {
        assert!(started.elapsed() < timeout, "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(25)).await;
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
    let netem = [(hub, hub_end), (worker_ns, "eth0")]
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
    println!(
        "impairment: this kernel has no sch_netem (`tc qdisc add ... netem`: \"Specified qdisc \
         kind is unknown\"), so {worker_ns}'s link gets the kernel's token bucket filter \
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
fn fetch_seconds(ns: &str, url: &str, n: usize) -> f64 {
    let script = "import sys, time, urllib.request as u\n\
                  t = time.monotonic(); u.urlopen(sys.argv[1], timeout=30).read()\n\
                  print(time.monotonic() - t)";
    let mut times: Vec<f64> = (0..n)
        .map(|_| {
            let out = Hosts::on(ns, Path::new("python3"))
                .args(["-c", script, url])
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

fn without_timings(mut labels: Value) -> Value {
    for a in labels["annotations"].as_array_mut().into_iter().flatten() {
        if let Some(d) = a["diagnostics"].as_object_mut() {
            d.remove("stage_ms");
        }
    }
    labels
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "needs root: run by scripts/test on its own (cargo test --test cluster_netns -- --ignored)"]
async fn a_cluster_of_namespaces_survives_a_partition_past_the_lease_and_a_bad_link() {
    let tag = format!("l3d{}", std::process::id() % 100_000);
    if let Some(why) = unavailable(&tag) {
        println!("SKIPPED: the multi-host cluster test cannot run here: {why}");
        return;
    }
    let hosts = Hosts::create(&tag).unwrap_or_else(|e| panic!("setting up the hosts: {e}"));
    let dir = temp_dir("netns");
    std::fs::set_permissions(&dir, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    let data = dir.join("data");
    synth_into(&data, 30, 17, la3d_synth::Profile::Realistic);
    let _postgres = Postgres::start(&hosts.hub, &dir.join("pg"));

    let mut serve = Hosts::on(&hosts.hub, &la3d());
    serve
        .args(["serve", "--db", "postgres://la3d@127.0.0.1:5432/postgres"])
        .args(["--listen", &format!("0.0.0.0:{PORT}"), "--data-root"])
        .arg(&dir)
        .args(["--admin-token", ADMIN, "--worker-token", WORKER])
        .args(["--lease-seconds", &LEASE_SECONDS.to_string()])
        .args(["--retry-base-ms", "50"]);
    let (mut server, line, _) = start(serve, &dir.join("serve.log"));
    assert!(line.starts_with("listening on "), "{line}");
    let base = format!("http://10.201.0.2:{PORT}");
    let api = Api {
        client: Client::new(&base, Some(ADMIN.into())).unwrap(),
        http: reqwest::Client::builder()
            .timeout(Duration::from_secs(30))
            .build()
            .unwrap(),
        base,
    };

    // The impaired link's cost, measured before any work runs.
    let clean = fetch_seconds(
        &hosts.workers[2],
        &format!("http://10.201.3.1:{PORT}/v1/openapi.json"),
        5,
    );
    let impairment = impair(&hosts.hub, &hosts.workers[1], "w2");
    let impaired = fetch_seconds(
        &hosts.workers[1],
        &format!("http://10.201.2.1:{PORT}/v1/openapi.json"),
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
            artifacts: Some(data.join("artifacts").display().to_string()),
            ..SubmitDataset::new(
                "netns-30",
                data.join("instances.json").display().to_string(),
                data.join("images").display().to_string(),
            )
        })
        .await
        .unwrap()
        .id;

    let mut workers: Vec<(Child, String, BufReader<ChildStdout>)> = hosts
        .workers
        .iter()
        .enumerate()
        .map(|(i, ns)| {
            let mut cmd = Hosts::on(ns, &la3d());
            cmd.args([
                "work",
                "--coordinator",
                &format!("http://10.201.{}.1:{PORT}", i + 1),
            ])
            .args(["--token", WORKER, "--slots", "2", "--grace-seconds", "5"]);
            let (child, line, out) = start(cmd, &dir.join(format!("worker{}.log", i + 1)));
            let id = line.strip_prefix("worker ").unwrap_or(&line).to_string();
            (child, id, out)
        })
        .collect();

    // Cut the first worker's link while it holds a job, for four leases. A job takes
    // milliseconds, so the worker may finish what it held between the check and the cut:
    // then the link comes back and the cut is made again, until it holds one at the cut.
    let victim = workers[0].1.clone();
    let mut tries = 0;
    let (cut, held_at_cut) = loop {
        tries += 1;
        assert!(tries <= 20, "the first worker never held a job at the cut");
        wait_for(
            "the first worker to hold a job",
            Duration::from_secs(60),
            || async {
                api.client
                    .workers()
                    .await
                    .is_ok_and(|l| l.workers.iter().any(|w| w.id == victim && w.running > 0))
            },
        )
        .await;
        must(&["-n", &hosts.hub, "link", "set", "w1", "down"]);
        let cut = Instant::now();
        let held = api.client.workers().await.unwrap();
        if held.workers.iter().any(|w| w.id == victim && w.running > 0) {
            break (cut, held);
        }
        must(&["-n", &hosts.hub, "link", "set", "w1", "up"]);
    };
    wait_for(
        "the cut worker's lease to be reaped",
        Duration::from_secs(30),
        || async { api.metric("la3d_lease_expiries_total").await >= 1.0 },
    )
    .await;
    tokio::time::sleep(Duration::from_secs(4 * LEASE_SECONDS).saturating_sub(cut.elapsed())).await;
    must(&["-n", &hosts.hub, "link", "set", "w1", "up"]);
    println!(
        "partitioned {} for {:.1} s (lease {LEASE_SECONDS} s); workers at the cut: {:?}",
        hosts.workers[0],
        cut.elapsed().as_secs_f64(),
        held_at_cut
            .workers
            .iter()
            .map(|w| (w.id.as_str(), w.running))
            .collect::<Vec<_>>()
    );

    // The cut worker's late result comes back after the heal and is refused.
    wait_for(
        "the cut worker's late result to be refused",
        Duration::from_secs(60),
        || async { api.metric("la3d_stale_results_total").await >= 1.0 },
    )
    .await;
    wait_for(
        "the dataset to finish",
        Duration::from_secs(300),
        || async {
            api.client
                .progress(id)
                .await
                .is_ok_and(|p| p.state == DatasetState::Done)
        },
    )
    .await;
    heal_impairment(impairment, &hosts.hub, &hosts.workers[1], "w2");
    let mut tallies = Vec::new();
    for (child, _, out) in &mut workers {
        terminate(child);
        tallies.push(tally(out));
    }
    println!("workers' (completed, lost) jobs: {tallies:?}");
    let log = std::fs::read_to_string(dir.join("worker1.log")).unwrap();
    assert!(
        tallies[0].1 >= 1 && log.contains("lease lost, result discarded"),
        "the cut worker was told its result came too late:\n{log}"
    );
    // The bad link's round trips can outlast the 2 s lease (TCP's retransmission backoff
    // across the link's drops: 2.4 s per document in one run of four here), so what
    // holds every time is that the worker claims work over it and that whatever it then
    // loses is refused, never applied (checked below: one result per job).
    assert!(
        tallies[1].0 + tallies[1].1 >= 1,
        "the worker on the bad link claimed work"
    );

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
        serde_json::from_slice(&std::fs::read(data.join("instances.json")).unwrap()).unwrap();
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
    let store = SqlStore::connect("postgres://la3d@10.201.0.2:5432/postgres")
        .await
        .unwrap();
    let mut jobs = BTreeSet::new();
    for kind in [JobKind::Scene, JobKind::Object] {
        for r in store.results_page(id, kind, 0, 100_000).await.unwrap() {
            assert!(jobs.insert(r.job_id), "job {} has two results", r.job_id);
        }
    }
    let total: i64 = progress.jobs.values().flat_map(|s| s.values()).sum();
    assert_eq!(jobs.len() as i64, total);

    let out = dir.join("label.json");
    let labelled = Command::new(la3d())
        .arg("label")
        .arg("--coco")
        .arg(data.join("instances.json"))
        .arg("--images")
        .arg(data.join("images"))
        .arg("--artifacts")
        .arg(data.join("artifacts"))
        .arg("--out")
        .arg(&out)
        .args(["--quiet", "--workers", "2"])
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(labelled.success());
    let labelled: Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    assert_eq!(without_timings(exported), without_timings(labelled));
    println!(
        "exported {} boxes, each object once; stale results refused: {}, leases reaped: {}",
        progress.boxes,
        api.metric("la3d_stale_results_total").await,
        api.metric("la3d_lease_expiries_total").await
    );
    terminate(&mut server);
    drop(hosts);
    let _ = std::fs::remove_dir_all(&dir);
}
