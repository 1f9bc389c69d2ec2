//! End to end, with real processes: `la3d serve`, three `la3d work` processes and a
//! 30-image synthetic dataset, on SQLite and on PostgreSQL. One worker is killed with
//! SIGKILL while it holds jobs and another is stopped and restarted; afterwards every
//! object has exactly one box or one recorded reason and the export equals what
//! `la3d label` writes. And `la3d label` itself, killed mid-run, resumes.

use std::collections::BTreeSet;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use la3d_api::{Client, DatasetState, SubmitDataset};
use la3d_store::{Backend, JobKind, Reports, SqlStore};
use serde_json::Value;

fn la3d() -> Command {
    Command::new(env!("CARGO_BIN_EXE_la3d"))
}

use la3d_testkit::{cameras_file as cameras, temp_dir};

fn synth(out: &Path, images: u32, seed: u64) {
    let status = la3d()
        .args([
            "synth",
            "--images",
            &images.to_string(),
            "--seed",
            &seed.to_string(),
        ])
        .args(["--profile", "realistic", "--cameras"])
        .arg(cameras())
        .arg("--out")
        .arg(out)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(status.success());
}

/// Starts a process and returns it with the first line it prints (its address or id).
fn start(cmd: &mut Command) -> (Child, String) {
    let mut child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    (child, line.trim().to_string())
}

fn terminate(child: &mut Child) {
    let _ = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status();
    let _ = child.wait();
}

fn worker(base: &str) -> (Child, String) {
    let (child, line) = start(la3d().args([
        "work",
        "--coordinator",
        base,
        "--slots",
        "2",
        "--grace-seconds",
        "10",
    ]));
    let id = line.strip_prefix("worker ").unwrap_or(&line).to_string();
    (child, id)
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

fn without_timings(mut labels: Value) -> Value {
    for a in labels["annotations"].as_array_mut().into_iter().flatten() {
        if let Some(d) = a["diagnostics"].as_object_mut() {
            d.remove("stage_ms");
        }
    }
    labels
}

fn label_into(data: &Path, out: &Path) -> Value {
    let status = la3d()
        .arg("label")
        .arg("--coco")
        .arg(data.join("instances.json"))
        .arg("--images")
        .arg(data.join("images"))
        .arg("--artifacts")
        .arg(data.join("artifacts"))
        .arg("--out")
        .arg(out)
        .args(["--quiet", "--workers", "2"])
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(status.success());
    serde_json::from_slice(&std::fs::read(out).unwrap()).unwrap()
}

async fn a_cluster_survives_a_killed_and_a_restarted_worker(backend: Backend) {
    let Some(db) = la3d_store::testing::fresh_url(backend).await else {
        return;
    };
    let dir = temp_dir("cluster");
    let data = dir.join("data");
    synth(&data, 30, 17);
    let (mut server, line) = start(
        la3d()
            .args([
                "serve",
                "--db",
                &db,
                "--listen",
                "127.0.0.1:0",
                "--data-root",
            ])
            .arg(&dir)
            .args(["--lease-seconds", "2", "--retry-base-ms", "50"]),
    );
    let base = line.strip_prefix("listening on ").unwrap().to_string();
    // The admin's side through the contract's typed client.
    let api = Client::new(&base, None).unwrap();
    let submitted = api
        .submit(&SubmitDataset {
            artifacts: Some(data.join("artifacts").display().to_string()),
            ..SubmitDataset::new(
                "synthetic-30",
                data.join("instances.json").display().to_string(),
                data.join("images").display().to_string(),
            )
        })
        .await
        .unwrap();
    let id = submitted.id;
    let mut workers: Vec<(Child, String)> = (0..3).map(|_| worker(&base)).collect();

    // SIGKILL the first worker while it holds jobs.
    let victim = workers[0].1.clone();
    wait_for(
        "the first worker to hold a job",
        Duration::from_secs(60),
        || async {
            api.workers()
                .await
                .unwrap()
                .workers
                .iter()
                .any(|w| w.id == victim && w.running > 0)
        },
    )
    .await;
    workers[0].0.kill().unwrap();
    workers[0].0.wait().unwrap();
    // Stop the second one gracefully and start a fresh worker in its place.
    terminate(&mut workers[1].0);
    workers.push(worker(&base));

    wait_for(
        "the dataset to finish",
        Duration::from_secs(300),
        || async { api.progress(id).await.unwrap().state == DatasetState::Done },
    )
    .await;
    for (child, _) in workers.iter_mut().skip(1) {
        terminate(child);
    }
    let p = api.progress(id).await.unwrap();
    let metrics = reqwest::get(format!("{base}/metrics"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let expiries: i64 = metrics
        .lines()
        .find_map(|l| l.strip_prefix("la3d_lease_expiries_total "))
        .unwrap()
        .parse()
        .unwrap();
    assert!(
        expiries >= 1,
        "the killed worker's leases were reaped:\n{metrics}"
    );
    let objects = &p.jobs["object"];
    assert!(!objects.contains_key("blocked") && !objects.contains_key("available"));
    assert!(p.failed.is_empty(), "{p:?}");

    // Every object: exactly one box or one recorded reason.
    let exported: Value = serde_json::from_slice(&api.export_bytes(id).await.unwrap()).unwrap();
    let unlabelled = api.unlabelled(id).await.unwrap();
    let boxed: Vec<i64> = exported["annotations"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["coco_annotation_id"].as_i64().unwrap())
        .collect();
    let reasons: Vec<i64> = unlabelled.objects.iter().map(|o| o.annotation_id).collect();
    let coco: Value =
        serde_json::from_slice(&std::fs::read(data.join("instances.json")).unwrap()).unwrap();
    let all: BTreeSet<i64> = coco["annotations"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["id"].as_i64().unwrap())
        .collect();
    let mut accounted = boxed.clone();
    accounted.extend(&reasons);
    accounted.sort_unstable();
    assert_eq!(
        accounted,
        all.iter().copied().collect::<Vec<_>>(),
        "each object once"
    );
    assert_eq!(boxed.len() as i64, p.boxes);

    // No job was done twice: one succeeded result per job in the store.
    let store = SqlStore::connect(&db).await.unwrap();
    let mut ids = BTreeSet::new();
    for kind in [JobKind::Scene, JobKind::Object] {
        let rows = store.results_page(id, kind, 0, 100_000).await.unwrap();
        for r in rows {
            assert!(ids.insert(r.job_id));
        }
    }
    let total_jobs: i64 = p.jobs.values().flat_map(|s| s.values()).sum();
    assert_eq!(ids.len() as i64, total_jobs);

    let labelled = label_into(&data, &dir.join("label.json"));
    assert_eq!(without_timings(exported), without_timings(labelled));
    terminate(&mut server);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sqlite_cluster_survives_a_killed_and_a_restarted_worker() {
    a_cluster_survives_a_killed_and_a_restarted_worker(Backend::Sqlite).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_cluster_survives_a_killed_and_a_restarted_worker() {
    a_cluster_survives_a_killed_and_a_restarted_worker(Backend::Postgres).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn label_resumes_after_being_killed() {
    let dir = temp_dir("resume");
    let data = dir.join("data");
    synth(&data, 40, 23);
    let out = dir.join("labels.json");
    let mut run = la3d()
        .arg("label")
        .arg("--coco")
        .arg(data.join("instances.json"))
        .arg("--artifacts")
        .arg(data.join("artifacts"))
        .arg("--out")
        .arg(&out)
        .args(["--quiet", "--workers", "2"])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let db = format!("sqlite://{}.la3d.sqlite", out.display());
    let started = Instant::now();
    loop {
        if let Ok(store) = SqlStore::connect(&db).await {
            let done: i64 = store
                .job_counts()
                .await
                .unwrap_or_default()
                .iter()
                .filter(|(k, s, _)| *k == JobKind::Object && *s == la3d_store::JobState::Succeeded)
                .map(|(_, _, n)| n)
                .sum();
            if done >= 5 {
                break;
            }
        }
        assert!(started.elapsed() < Duration::from_secs(120), "no progress");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    run.kill().unwrap();
    run.wait().unwrap();
    assert!(!out.exists(), "killed before it finished");

    let resumed = la3d()
        .arg("label")
        .arg("--coco")
        .arg(data.join("instances.json"))
        .arg("--artifacts")
        .arg(data.join("artifacts"))
        .arg("--out")
        .arg(&out)
        .args(["--workers", "2"])
        .output()
        .unwrap();
    assert!(resumed.status.success());
    let stderr = String::from_utf8_lossy(&resumed.stderr);
    assert!(stderr.contains("resuming dataset"), "{stderr}");
    let labels: Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    let coco = la3d_formats::coco::parse_instances(
        "instances.json",
        &std::fs::read(data.join("instances.json")).unwrap(),
    )
    .unwrap();
    let (direct, _) = la3d_pipeline::run::label_dataset(
        &coco,
        &la3d_pipeline::jobs::Sources::artifacts(&data.join("artifacts")),
        &la3d_formats::selection::SelectionRules::default(),
        &la3d_pipeline::PipelineConfig::default(),
    );
    assert_eq!(
        without_timings(labels),
        without_timings(serde_json::to_value(&direct).unwrap())
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
