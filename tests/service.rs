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

/// The review's durability: an annotator's edits stream to `la3d serve`, which is killed
/// with SIGKILL mid-stream and restarted on the same store. Every edit it acknowledged is
/// there, in order, as the box and as an event; at most the one in flight is beyond them.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_coordinator_loses_no_acknowledged_edit() {
    use la3d_api::{CameraBox, ReviewChange, ReviewChangeBody, ReviewClaimBody, ReviewOrder};
    use la3d_store::review::Review;
    let dir = temp_dir("review-kill");
    let data = dir.join("data");
    synth(&data, 4, 31);
    let out = dir.join("labels.json");
    label_into(&data, &out);
    let db = format!("sqlite://{}.la3d.sqlite", out.display());
    let serve = || {
        start(
            la3d()
                .args(["serve", "--db", &db, "--listen", "127.0.0.1:0"])
                .args(["--admin-token", "kill-admin", "--data-root"])
                .arg(&dir),
        )
    };
    let (mut server, line) = serve();
    let base = line.strip_prefix("listening on ").unwrap().to_string();
    let admin = Client::new(&base, Some("kill-admin".into())).unwrap();
    let id = admin.datasets().await.unwrap().datasets[0].id;
    admin.open_review(id).await.unwrap();
    let image = admin
        .claim_review(
            id,
            &ReviewClaimBody {
                annotator: "kim".into(),
                order: ReviewOrder::Image,
            },
        )
        .await
        .unwrap()
        .image
        .unwrap();
    let token = image.lease_token.clone().unwrap();
    let target = image.boxes.iter().find(|b| b.current.is_some()).unwrap();
    let (annotation, start_box) = (target.annotation_id, target.current.unwrap());
    // Edit i puts the centre i millimetres to the right of where it was.
    let edit = move |i: usize| CameraBox {
        center_cam: [
            start_box.center_cam[0] + i as f64 * 1e-3,
            start_box.center_cam[1],
            start_box.center_cam[2],
        ],
        ..start_box
    };
    let acknowledged = std::sync::Arc::new(std::sync::Mutex::new(Vec::<i64>::new()));
    let stream = {
        let (acknowledged, client, image_id) =
            (acknowledged.clone(), admin.clone(), image.image_id);
        let mut version = image.version;
        tokio::spawn(async move {
            for i in 1.. {
                let body = ReviewChangeBody {
                    token: token.clone(),
                    version,
                    change: ReviewChange::Edit {
                        annotation_id: annotation,
                        new_box: edit(i),
                    },
                };
                match client.change_review(id, image_id, &body).await {
                    Ok(answer) => {
                        version = answer.version;
                        acknowledged.lock().unwrap().push(answer.version);
                    }
                    Err(_) => break,
                }
            }
        })
    };
    wait_for("25 acknowledged edits", Duration::from_secs(60), || {
        let n = acknowledged.lock().unwrap().len();
        async move { n >= 25 }
    })
    .await;
    server.kill().unwrap();
    server.wait().unwrap();
    stream.await.unwrap();
    let acked = acknowledged.lock().unwrap().clone();
    let n = acked.len();
    assert_eq!(
        acked,
        (1..=n as i64)
            .map(|k| image.version + k)
            .collect::<Vec<_>>()
    );

    let (mut server, line) = serve();
    let base = line.strip_prefix("listening on ").unwrap().to_string();
    let admin = Client::new(&base, Some("kill-admin".into())).unwrap();
    let stored = admin.review_image(id, image.image_id).await.unwrap();
    let beyond = usize::try_from(stored.version - image.version).unwrap() - n;
    assert!(
        beyond <= 1,
        "{n} acknowledged, the store is {beyond} beyond them"
    );
    let b = stored
        .boxes
        .iter()
        .find(|b| b.annotation_id == annotation)
        .unwrap();
    assert_eq!(b.current.unwrap(), edit(n + beyond));
    let store = SqlStore::connect(&db).await.unwrap();
    let events: Vec<CameraBox> = store
        .review_events(id)
        .await
        .unwrap()
        .into_iter()
        .filter(|e| e.image_id == image.image_id && e.annotation_id == Some(annotation))
        .map(|e| {
            let after: la3d_store::review::BoxState =
                serde_json::from_value(e.after.unwrap()).unwrap();
            serde_json::from_value(after.current.unwrap()).unwrap()
        })
        .collect();
    assert_eq!(events, (1..=n + beyond).map(edit).collect::<Vec<_>>());
    eprintln!("{n} edits acknowledged before SIGKILL, all kept ({beyond} in flight also kept)");

    // `la3d review`: the refined export has the edited box, the pseudo one the pipeline's,
    // the report counts one refined box.
    let review = |args: &[&str]| {
        let out = la3d()
            .arg("review")
            .args(args)
            .args(["--coordinator", &base, "--token", "kill-admin"])
            .args(["--dataset", &id.to_string()])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout).unwrap()
    };
    let centre_of = |file: &Path| -> [f64; 3] {
        let v: Value = serde_json::from_slice(&std::fs::read(file).unwrap()).unwrap();
        let a = v["annotations"]
            .as_array()
            .unwrap()
            .iter()
            .find(|a| a["coco_annotation_id"] == annotation)
            .unwrap()
            .clone();
        serde_json::from_value(a["center_cam"].clone()).unwrap()
    };
    let (refined, pseudo) = (dir.join("refined.json"), dir.join("pseudo.json"));
    review(&["export", "--out", refined.to_str().unwrap()]);
    review(&["export", "--pseudo", "--out", pseudo.to_str().unwrap()]);
    let got = centre_of(&refined);
    for (g, want) in got.iter().zip(edit(n + beyond).center_cam) {
        assert!((g - want).abs() < 1e-9);
    }
    assert_eq!(centre_of(&pseudo), start_box.center_cam);
    let report = review(&["report", "--json"]);
    let report: la3d_api::ReviewReport = serde_json::from_str(&report).unwrap();
    assert_eq!(report.boxes.last().unwrap().refined, 1);
    assert!(review(&["report"]).contains("refined"));
    terminate(&mut server);
}
