//! End to end, with real processes: `la3d serve`, three `la3d work` processes and a
//! 30-image synthetic dataset, on SQLite and on PostgreSQL. One worker is killed with
//! SIGKILL while it holds jobs and another is stopped and restarted; afterwards every
//! object has exactly one box or one recorded reason and the export equals what
//! `la3d label` writes. And `la3d label` itself, killed mid-run, resumes.
//!
//! The worker killed while it holds a lease holds one for certain: it alone takes the
//! `noop` kind, and is killed while the store shows its job that sleeps running. Every
//! process a test starts is a `Proc`, killed when the test ends, passing or failing.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
use la3d_testkit::{wait_for, without_timings};

use std::collections::BTreeSet;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use la3d_api::{Client, DatasetState, SubmitDataset};
use la3d_store::{Backend, JobKind, JobState, Reports, SqlStore};
use serde_json::Value;

fn la3d() -> Command {
    Command::new(env!("CARGO_BIN_EXE_la3d"))
}

use la3d_testkit::process::{hold_job, Proc};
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
fn start(cmd: &mut Command) -> (Proc, String) {
    start_logging(cmd, Stdio::null())
}

/// [`start`], its log (stderr) going to `log`.
fn start_logged(cmd: &mut Command, log: &Path) -> (Proc, String) {
    start_logging(cmd, std::fs::File::create(log).unwrap().into())
}

fn start_logging(cmd: &mut Command, stderr: Stdio) -> (Proc, String) {
    let mut child = Proc(cmd.stdout(Stdio::piped()).stderr(stderr).spawn().unwrap());
    let mut line = String::new();
    let mut out = BufReader::new(child.0.stdout.take().unwrap());
    out.read_line(&mut line).unwrap();
    // Kept open: a process whose stdout is closed fails its last line (a broken pipe),
    // and its log would end with the panic.
    child.0.stdout = Some(out.into_inner());
    (child, line.trim().to_string())
}

fn worker(base: &str, kinds: &str) -> (Proc, String) {
    let (child, line) = start(la3d().args([
        "work",
        "--coordinator",
        base,
        "--slots",
        "2",
        "--grace-seconds",
        "10",
        "--kinds",
        kinds,
    ]));
    let id = line.strip_prefix("worker ").unwrap_or(&line).to_string();
    (child, id)
}

/// Noop jobs in `state`, over every dataset, as the store has them now.
async fn noops(store: &SqlStore, state: la3d_store::JobState) -> i64 {
    la3d_testkit::process::jobs_in(store, JobKind::Noop, state).await
}

/// Submits the dataset `la3d synth` wrote into `data`, with its artifacts; its id.
async fn submit_synthetic(api: &Client, name: &str, data: &Path) -> i64 {
    api.submit(&SubmitDataset {
        artifacts: Some(data.join("artifacts").display().to_string()),
        ..SubmitDataset::new(
            name,
            data.join("instances.json").display().to_string(),
            data.join("images").display().to_string(),
        )
    })
    .await
    .unwrap()
    .id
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
    let store = SqlStore::connect(&db).await.unwrap();
    let mut workers: Vec<(Proc, String)> = vec![worker(&base, "scene,object,noop")];
    workers.extend((0..2).map(|_| worker(&base, "scene,object")));

    // SIGKILL the first worker while it holds a lease: the job that sleeps, which only it
    // takes, seen running in the store. Should it end before it is seen (a stall longer
    // than the job), another is made.
    let mut held = 0;
    loop {
        held += 1;
        assert!(held <= 5, "the first worker never held the long job");
        let done = noops(&store, la3d_store::JobState::Succeeded).await;
        hold_job(&store, &format!("hold-{held}"), Duration::from_secs(3)).await;
        wait_for(
            "the first worker to hold the long job",
            Duration::from_secs(60),
            || async {
                noops(&store, la3d_store::JobState::Running).await == 1
                    || noops(&store, la3d_store::JobState::Succeeded).await > done
            },
        )
        .await;
        workers[0].0.kill();
        if noops(&store, la3d_store::JobState::Running).await == 1 {
            break;
        }
        workers[0] = worker(&base, "scene,object,noop");
    }
    // Stop the second one gracefully and start a fresh worker in its place; it takes the
    // killed worker's held job once its lease is reaped.
    workers[1].0.terminate();
    workers.push(worker(&base, "scene,object,noop"));

    wait_for(
        "the dataset and the held job to finish",
        Duration::from_secs(300),
        || async {
            api.progress(id).await.unwrap().state == DatasetState::Done
                && noops(&store, la3d_store::JobState::Succeeded).await == held
        },
    )
    .await;
    for (child, _) in workers.iter_mut().skip(1) {
        child.terminate();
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
    let objects = &p.jobs[&JobKind::Object];
    assert!(
        !objects.contains_key(&JobState::Blocked) && !objects.contains_key(&JobState::Available)
    );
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
    server.terminate();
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
    let mut run = Proc(
        la3d()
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
            .unwrap(),
    );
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
    run.kill();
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
                image: None,
                reopen: false,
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
    server.kill();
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
    server.terminate();
}

/// The LabelAny3D authors' refinement tool, both ways: `la3d review annotator-export`
/// writes its layout; what the tool writes back (its sizes as `[h, w, l]`, its own
/// `R_cam`, corners in Omni3D order) is imported from the corners as events: a box moved
/// and turned is refined to exactly that box, a box deleted there is rejected, the rest
/// accepted, a deleted image discarded, the tool's time and annotator kept; a folder with
/// a corner set that is no box is refused by name and its image left unclaimed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_authors_annotator_round_trip() {
    use la3d_api::{BoxStatus, DiscardReason, ReviewImageState};
    use la3d_formats::annotator::AnnotatorBox;
    use la3d_geometry::{Box3D, Rotation3, Vector3};
    let dir = temp_dir("annotator");
    let data = dir.join("data");
    synth(&data, 4, 5);
    let out = dir.join("labels.json");
    label_into(&data, &out);
    let db = format!("sqlite://{}.la3d.sqlite", out.display());
    let (mut server, line) = start(
        la3d()
            .args(["serve", "--db", &db, "--listen", "127.0.0.1:0"])
            .args(["--admin-token", "tool-admin", "--data-root"])
            .arg(&dir),
    );
    let base = line.strip_prefix("listening on ").unwrap().to_string();
    let admin = Client::new(&base, Some("tool-admin".into())).unwrap();
    let id = admin.datasets().await.unwrap().datasets[0].id;
    admin.open_review(id).await.unwrap();
    let review = |args: &[&str]| {
        la3d()
            .arg("review")
            .args(args)
            .args(["--coordinator", &base, "--token", "tool-admin"])
            .args(["--dataset", &id.to_string()])
            .output()
            .unwrap()
    };
    let tool = dir.join("tool");
    let exported = review(&["annotator-export", "--out", tool.to_str().unwrap()]);
    assert!(
        exported.status.success(),
        "{}",
        String::from_utf8_lossy(&exported.stderr)
    );

    // The layout: one folder per image, each file as the tool reads it.
    let labels: Value = serde_json::from_slice(&admin.export_bytes(id).await.unwrap()).unwrap();
    let mut folders: Vec<(std::path::PathBuf, i64, Vec<AnnotatorBox>)> = Vec::new();
    for image in labels["images"].as_array().unwrap() {
        let image_id = image["coco_image_id"].as_i64().unwrap();
        // Named by the image id: file stems repeat across an image tree's folders.
        let folder = tool.join(image_id.to_string());
        let cam: Value =
            serde_json::from_slice(&std::fs::read(folder.join("cam_params.json")).unwrap())
                .unwrap();
        assert_eq!(cam["K"], image["K"]);
        assert_eq!(
            (cam["W"].clone(), cam["H"].clone()),
            (image["width"].clone(), image["height"].clone())
        );
        let png = std::fs::read(folder.join("input.png")).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let ply = std::fs::read(folder.join("depth_scene.ply")).unwrap();
        let text = String::from_utf8_lossy(&ply[..300.min(ply.len())]).to_string();
        let n: usize = text
            .lines()
            .find_map(|l| l.strip_prefix("element vertex "))
            .unwrap()
            .parse()
            .unwrap();
        let header = text.find("end_header\n").unwrap() + "end_header\n".len();
        assert!(n > 1000);
        assert_eq!(
            ply.len(),
            header + 15 * n,
            "binary x, y, z floats and r, g, b bytes"
        );
        let which: Value =
            serde_json::from_slice(&std::fs::read(folder.join("la3d_image.json")).unwrap())
                .unwrap();
        assert_eq!(
            (which["dataset"].as_i64(), which["image_id"].as_i64()),
            (Some(id), Some(image_id))
        );
        let boxes: Vec<AnnotatorBox> =
            serde_json::from_slice(&std::fs::read(folder.join("3dbbox.json")).unwrap()).unwrap();
        let stored = admin.review_image(id, image_id).await.unwrap();
        for b in &boxes {
            let ours = stored
                .boxes
                .iter()
                .find(|x| x.annotation_id.to_string() == b.obj_id)
                .unwrap();
            assert_eq!(b.category_name, ours.category_name);
            let c = ours.current.unwrap();
            assert_eq!(
                (b.center_cam, b.dimensions, b.R_cam),
                (c.center_cam, c.dimensions, c.r_cam)
            );
        }
        folders.push((folder, image_id, boxes));
    }
    folders.sort_by_key(|(_, _, b)| std::cmp::Reverse(b.len()));
    assert!(
        folders.len() >= 3 && folders[0].2.len() >= 3,
        "a folder with three boxes"
    );

    // What the tool writes: the first box moved 0.2 m and turned 10 degrees about its own
    // up, the second deleted, the rest as they were; sizes written [h, w, l].
    let written = |b: &Box3D, obj_id: &str, category: &str| {
        let mut a = AnnotatorBox::from_box(obj_id, category, b);
        let [w, h, l] = a.dimensions;
        a.dimensions = [h, w, l];
        a
    };
    let as_box =
        |a: &AnnotatorBox| Box3D::from_omni3d(a.center_cam, a.dimensions, a.R_cam, 1e-6).unwrap();
    let (edited_folder, edited_image, boxes) = folders[0].clone();
    let first = as_box(&boxes[0]);
    let turned = Box3D::new(
        first.center_in_cam + Vector3::new(0.2, 0.0, 0.0),
        first.dimensions_whl_m,
        first.cam_from_obj * Rotation3::from_axis_angle(&Vector3::y_axis(), 10f64.to_radians()),
    )
    .unwrap();
    let mut refined = vec![written(&turned, &boxes[0].obj_id, &boxes[0].category_name)];
    for b in &boxes[2..] {
        refined.push(written(&as_box(b), &b.obj_id, &b.category_name));
    }
    std::fs::write(
        edited_folder.join("3dbox_refined.json"),
        serde_json::to_vec_pretty(&refined).unwrap(),
    )
    .unwrap();
    std::fs::write(
        edited_folder.join("annotation_meta.json"),
        br#"{"annotator": "Jin", "durationSeconds": 12.5, "boundingBoxCount": 2}"#,
    )
    .unwrap();
    let (deleted_folder, deleted_image, _) = folders[1].clone();
    std::fs::write(
        deleted_folder.join("deleted.json"),
        br#"{"annotator": "Jin"}"#,
    )
    .unwrap();
    let (broken_folder, broken_image, broken_boxes) = folders[2].clone();
    let mut skewed = broken_boxes[0].clone();
    skewed.bbox3D_cam[6] = [
        skewed.bbox3D_cam[6][0] + 0.4,
        skewed.bbox3D_cam[6][1],
        skewed.bbox3D_cam[6][2],
    ];
    std::fs::write(
        broken_folder.join("3dbox_refined.json"),
        serde_json::to_vec(&vec![skewed]).unwrap(),
    )
    .unwrap();

    let imported = review(&["annotator-import", "--dir", tool.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&imported.stderr).to_string();
    assert!(!imported.status.success(), "a folder was refused: {stderr}");
    let refused = broken_folder
        .join("3dbox_refined.json")
        .display()
        .to_string();
    assert!(
        stderr.contains(&refused) && stderr.contains("record 0") && stderr.contains("bbox3D_cam"),
        "{stderr}"
    );
    assert!(stderr.contains("2 images imported"), "{stderr}");

    let after = admin.review_image(id, edited_image).await.unwrap();
    assert_eq!(after.state, ReviewImageState::Done);
    let status = |obj: &str| {
        after
            .boxes
            .iter()
            .find(|b| b.annotation_id.to_string() == obj)
            .unwrap()
            .clone()
    };
    let moved = status(&boxes[0].obj_id);
    assert_eq!(
        (moved.status, moved.annotator.as_deref()),
        (BoxStatus::Refined, Some("Jin"))
    );
    let got = as_box(&AnnotatorBox {
        center_cam: moved.current.unwrap().center_cam,
        dimensions: moved.current.unwrap().dimensions,
        R_cam: moved.current.unwrap().r_cam,
        ..boxes[0].clone()
    });
    for (p, q) in got.corners().iter().zip(turned.corners()) {
        assert!((p - q).norm() < 1e-9, "{p} vs {q}");
    }
    for (g, w) in got.dimensions_whl_m.iter().zip(first.dimensions_whl_m) {
        assert!(
            (g - w).abs() < 1e-9,
            "the sizes in la3d's order, not the tool's"
        );
    }
    let gone = status(&boxes[1].obj_id);
    assert_eq!(gone.status, BoxStatus::Rejected);
    assert_eq!(
        gone.reason.as_deref(),
        Some("other: deleted in 3d_annotator")
    );
    for b in &boxes[2..] {
        assert_eq!(status(&b.obj_id).status, BoxStatus::Accepted);
    }
    let discarded = admin.review_image(id, deleted_image).await.unwrap();
    assert_eq!(
        (discarded.state, discarded.discarded),
        (ReviewImageState::Done, Some(DiscardReason::WrongGeometry))
    );
    let untouched = admin.review_image(id, broken_image).await.unwrap();
    assert_eq!(
        (untouched.state, untouched.version),
        (ReviewImageState::Open, 0)
    );
    // A record naming a box the image does not have is refused before the claim too: the
    // image stays free (before, it was claimed first and then held for the lease).
    for bad in ["999", "../../etc/passwd"] {
        let mut named = broken_boxes[0].clone();
        named.obj_id = bad.to_string();
        std::fs::write(
            broken_folder.join("3dbox_refined.json"),
            serde_json::to_vec(&vec![named]).unwrap(),
        )
        .unwrap();
        let again = review(&["annotator-import", "--dir", tool.to_str().unwrap()]);
        let stderr = String::from_utf8_lossy(&again.stderr).to_string();
        assert!(
            !again.status.success() && stderr.contains(&refused) && stderr.contains("obj_id"),
            "{bad}: {stderr}"
        );
        let free = admin.review_image(id, broken_image).await.unwrap();
        assert_eq!(
            (free.state, free.version, free.holder),
            (ReviewImageState::Open, 0, None),
            "{bad}"
        );
    }
    // Exporting again into the folder is fine; a folder naming another image is refused.
    std::fs::write(
        broken_folder.join("la3d_image.json"),
        format!(
            r#"{{"dataset": {id}, "image_id": {}}}"#,
            broken_image + 1000
        ),
    )
    .unwrap();
    let clash = review(&["annotator-export", "--out", tool.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&clash.stderr).to_string();
    assert!(
        !clash.status.success() && stderr.contains("from another export"),
        "{stderr}"
    );
    let report = admin.review_report(id).await.unwrap();
    assert_eq!((report.images_done, report.time_ms), (2, 12_500));
    // Scored on the one image imported and not discarded: one box moved 0.2 m and turned
    // 10 degrees, one rejected, the rest kept as the pipeline made them.
    let q = report.quality.unwrap();
    assert_eq!((q.images, q.predictions as usize), (1, boxes.len()));
    assert_eq!(q.ground_truth as usize, boxes.len() - 1);
    let mean = q.mean_iou.unwrap();
    let one = la3d_geometry::iou::iou_omni3d(&first.corners(), &turned.corners());
    let want = (one + (boxes.len() - 2) as f64) / (boxes.len() - 1) as f64;
    assert!((mean - want).abs() < 1e-9, "{mean} vs {want}");
    let table = review(&["report"]);
    let table = String::from_utf8_lossy(&table.stdout).to_string();
    assert!(
        table.contains("pseudo-label quality against the review (1 images"),
        "{table}"
    );
    eprintln!("{table}");
    server.terminate();
}

/// Every line of a JSON log, parsed (a line that is not JSON fails the test).
fn json_lines(path: &Path) -> Vec<Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}")))
        .collect()
}

/// The value of `field` in any span of a JSON log line.
fn span_field<'a>(line: &'a Value, span: &str, field: &str) -> Option<&'a Value> {
    line["spans"]
        .as_array()?
        .iter()
        .find(|s| s["name"] == span)?
        .get(field)
}

/// `la3d serve` over HTTPS, requiring client certificates, and a `la3d work` with the
/// test's CA and a client certificate, label a dataset to the same boxes as `la3d label`;
/// both log JSON lines carrying the request id, dataset, job and worker. A coordinator
/// on plain HTTP beyond loopback warns.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn https_with_client_certificates_and_json_logs_end_to_end() {
    use la3d_testkit::tls::TestCa;
    let dir = temp_dir("https");
    let data = dir.join("data");
    synth(&data, 3, 23);
    let ca = TestCa::create(&dir.join("ca"), &["127.0.0.1"]);
    let serve_log = dir.join("serve.log");
    let (mut server, line) = start_logged(
        la3d()
            .args(["--log-format", "json", "serve", "--listen", "127.0.0.1:0"])
            .arg("--db")
            .arg(format!("sqlite://{}", dir.join("store.sqlite").display()))
            .arg("--data-root")
            .arg(&dir)
            .arg("--tls-cert")
            .arg(&ca.server_cert)
            .arg("--tls-key")
            .arg(&ca.server_key)
            .arg("--tls-client-ca")
            .arg(&ca.ca)
            .env("LA3D_LOG", "info,la3d_coordinator=debug"),
        &serve_log,
    );
    let base = line.strip_prefix("listening on ").unwrap().to_string();
    assert!(base.starts_with("https://127.0.0.1:"), "{base}");

    let read = TestCa::read;
    let tls = la3d_api::client::ClientTls {
        ca_pem: Some(read(&ca.ca)),
        identity_pem: Some(ca.client_identity()),
    };
    let api = Client::with_tls(&base, None, Duration::from_secs(30), &tls).unwrap();
    let id = submit_synthetic(&api, "https-3", &data).await;
    let work_log = dir.join("work.log");
    let (mut worker, _) = start_logged(
        la3d()
            .args(["--log-format", "json", "work", "--coordinator", &base])
            .arg("--ca-cert")
            .arg(&ca.ca)
            .arg("--client-cert")
            .arg(&ca.client_cert)
            .arg("--client-key")
            .arg(&ca.client_key)
            .env("LA3D_LOG", "info,la3d_worker=debug"),
        &work_log,
    );
    wait_for(
        "the dataset to finish",
        Duration::from_secs(120),
        || async { api.progress(id).await.unwrap().state == DatasetState::Done },
    )
    .await;
    let exported: Value = serde_json::from_slice(&api.export_bytes(id).await.unwrap()).unwrap();
    let labelled = label_into(&data, &dir.join("label.json"));
    assert_eq!(without_timings(exported), without_timings(labelled));
    worker.terminate();
    server.terminate();

    let served = json_lines(&serve_log);
    let requests: Vec<&Value> = served
        .iter()
        .filter(|l| span_field(l, "request", "id").is_some())
        .collect();
    assert!(!requests.is_empty(), "no request lines in {served:?}");
    for (field, what) in [
        ("dataset", "a dataset route"),
        ("job", "a job route"),
        ("worker", "a claim"),
    ] {
        assert!(
            requests
                .iter()
                .any(|l| span_field(l, "request", field).is_some()),
            "no request line names its {field} ({what})"
        );
    }
    let worked = json_lines(&work_log);
    let posted = worked
        .iter()
        .find(|l| l["message"] == "job posted")
        .unwrap_or_else(|| panic!("no job line in {worked:?}"));
    assert!(span_field(posted, "worker", "worker").is_some(), "{posted}");
    assert_eq!(span_field(posted, "job", "dataset"), Some(&Value::from(id)));
    assert!(span_field(posted, "job", "id").is_some(), "{posted}");

    // Plain HTTP beyond loopback: said at start; with a certificate, not.
    for with_tls in [false, true] {
        let log = dir.join("exposed.log");
        let mut cmd = la3d();
        cmd.args([
            "serve",
            "--listen",
            "0.0.0.0:0",
            "--admin-token",
            "a",
            "--worker-token",
            "w",
        ])
        .arg("--db")
        .arg(format!("sqlite://{}", dir.join("exposed.sqlite").display()))
        .arg("--data-root")
        .arg(&dir);
        if with_tls {
            cmd.arg("--tls-cert")
                .arg(&ca.server_cert)
                .arg("--tls-key")
                .arg(&ca.server_key);
        }
        let (mut exposed, line) = start_logged(&mut cmd, &log);
        assert!(line.starts_with("listening on "), "{line}");
        exposed.terminate();
        let said = std::fs::read_to_string(&log).unwrap();
        assert_eq!(
            said.contains("plain HTTP on 0.0.0.0:0 (beyond loopback)"),
            !with_tls,
            "{said}"
        );
    }
}

/// With `--otlp-endpoint`, a coordinator and a worker send their spans to a real
/// OpenTelemetry collector (rotel's): the coordinator's requests with their id, method,
/// path and dataset; the worker's jobs, each the root of a trace that holds the
/// coordinator's spans of the calls the job made (W3C trace context from worker to
/// coordinator). The spans still held when SIGTERM comes are sent before exit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_coordinator_and_a_worker_export_their_traces_to_a_real_collector() {
    use la3d_testkit::otel::Collector;
    let collector = Collector::start();
    let dir = temp_dir("otel");
    let data = dir.join("data");
    synth(&data, 2, 29);
    let (mut server, line) = start(
        la3d()
            .args(["serve", "--listen", "127.0.0.1:0", "--otlp-endpoint"])
            .arg(collector.endpoint())
            .arg("--db")
            .arg(format!("sqlite://{}", dir.join("store.sqlite").display()))
            .arg("--data-root")
            .arg(&dir),
    );
    let base = line.strip_prefix("listening on ").unwrap().to_string();
    let api = Client::new(&base, None).unwrap();
    let id = submit_synthetic(&api, "otel-2", &data).await;
    // The SDK's own variable, as every OpenTelemetry SDK reads it.
    let (mut work, _) = start(
        la3d()
            .args(["work", "--coordinator", &base])
            .env("OTEL_EXPORTER_OTLP_ENDPOINT", collector.endpoint()),
    );
    wait_for(
        "the dataset to finish",
        Duration::from_secs(120),
        || async { api.progress(id).await.unwrap().state == DatasetState::Done },
    )
    .await;
    let jobs: i64 = api
        .progress(id)
        .await
        .unwrap()
        .jobs
        .values()
        .flat_map(|states| states.values())
        .sum();
    work.terminate();
    server.terminate();

    // Both processes sent their spans before they exited; the collector logs what it
    // received a little after it answered, so the log is read until it holds them all.
    let started = Instant::now();
    loop {
        match traced(&collector.spans(), id, jobs) {
            Ok(()) => break,
            Err(e) if started.elapsed() > Duration::from_secs(30) => panic!("{e}"),
            Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
        }
    }
}

/// A collector that is not there costs a warning, not the run: `la3d label` writes its
/// boxes, says the spans were lost, and exits within the exporter's retries.
#[test]
fn a_missing_collector_is_a_warning_and_the_labels_are_written() {
    let dir = temp_dir("otel-missing");
    let data = dir.join("data");
    synth(&data, 2, 31);
    let dead = format!("http://127.0.0.1:{}", la3d_testkit::process::free_port());
    let started = Instant::now();
    let out = la3d()
        .args(["--otlp-endpoint", &dead, "label", "--quiet"])
        .arg("--coco")
        .arg(data.join("instances.json"))
        .arg("--images")
        .arg(data.join("images"))
        .arg("--artifacts")
        .arg(data.join("artifacts"))
        .arg("--out")
        .arg(dir.join("labels.json"))
        .env("NO_COLOR", "1")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(dir.join("labels.json").is_file());
    assert!(
        stderr.contains("OTLP export"),
        "no word of the lost spans: {stderr}"
    );
    assert!(started.elapsed() < Duration::from_secs(60));
}

/// What [`a_coordinator_and_a_worker_export_their_traces_to_a_real_collector`] expects of
/// the spans received: the submission's request span; one span per job, each a trace's
/// root holding the coordinator's span of its completion under one of the job's spans.
fn traced(spans: &[la3d_testkit::otel::Span], dataset: i64, jobs: i64) -> Result<(), String> {
    let of = |service: &str, name: &str| -> Vec<&la3d_testkit::otel::Span> {
        spans
            .iter()
            .filter(|s| s.service == service && s.name == name)
            .collect()
    };
    let requests = of("la3d-serve", "request");
    let job_spans = of("la3d-work", "job");
    if !requests.iter().any(|r| {
        r.attribute("path") == Some("/v1/datasets")
            && r.attribute("method") == Some("POST")
            && r.attribute("id").is_some_and(|i| i.starts_with("client-"))
    }) {
        return Err(format!("no span of the submission in {spans:#?}"));
    }
    if job_spans.len() as i64 != jobs {
        return Err(format!("{jobs} jobs, these job spans: {job_spans:#?}"));
    }
    let dataset = dataset.to_string();
    for job in &job_spans {
        if !job.parent_id.is_empty() || job.attribute("dataset") != Some(dataset.as_str()) {
            return Err(format!(
                "a job of dataset {dataset} starts its trace: {job:?}"
            ));
        }
        let job_id = job.attribute("id").ok_or(format!("no id: {job:?}"))?;
        let ids: BTreeSet<&str> = spans
            .iter()
            .filter(|s| s.service == "la3d-work" && s.trace_id == job.trace_id)
            .map(|s| s.id.as_str())
            .collect();
        let path = format!("/v1/jobs/{job_id}/complete");
        let completed = requests
            .iter()
            .find(|r| r.attribute("path") == Some(path.as_str()))
            .ok_or(format!("no span of job {job_id}'s completion"))?;
        if completed.trace_id != job.trace_id
            || !ids.contains(completed.parent_id.as_str())
            || completed.attribute("job") != Some(job_id)
        {
            return Err(format!(
                "the completion is not in the job's trace under one of its spans: \
                 {completed:?} {job:?}"
            ));
        }
    }
    Ok(())
}

/// Submits the dataset `la3d synth` wrote, uploaded under `prefix` (a bucket's URL).
async fn submit_bucket(api: &Client, name: &str, prefix: &str) -> i64 {
    api.submit(&SubmitDataset {
        artifacts: Some(format!("{prefix}/artifacts")),
        ..SubmitDataset::new(
            name,
            format!("{prefix}/instances.json"),
            format!("{prefix}/images"),
        )
    })
    .await
    .unwrap()
    .id
}

/// A dataset that lives only in a bucket of a real S3 server (moto): `la3d serve` reads
/// its COCO file from the bucket and `la3d work` its images and artifacts, with nothing on
/// a shared disk, and the export equals `la3d label`'s on the same files read locally.
/// A submission outside the bucket's root is refused; the worker's cache fetched each
/// object once; `la3d review export --out s3://...` writes the export into the bucket.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dataset_that_lives_only_in_a_bucket_is_labelled() {
    let Some(moto) = la3d_testkit::s3::Moto::start() else {
        return;
    };
    let dir = temp_dir("bucket");
    let data = dir.join("data");
    synth(&data, 4, 29);
    // One object's mesh is missing, in the bucket as on disk: that object alone is named.
    let mesh = std::fs::read_dir(data.join("artifacts"))
        .unwrap()
        .filter_map(|e| std::fs::read_dir(e.unwrap().path().join("objects")).ok())
        .flatten()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "glb" || x == "obj"))
        .unwrap();
    std::fs::remove_file(&mesh).unwrap();
    let mesh_folder = mesh
        .parent()
        .unwrap()
        .strip_prefix(&data)
        .unwrap()
        .display()
        .to_string();
    moto.create_bucket("la3d");
    moto.create_bucket("elsewhere");
    let uploaded = moto.upload_dir("la3d", "coco/val", &data);
    assert!(uploaded > 10, "{uploaded} objects");
    let labelled = label_into(&data, &dir.join("label.json"));
    // From here on no process can read the dataset from disk.
    std::fs::rename(&data, dir.join("gone")).unwrap();

    let with_env = |cmd: &mut Command| {
        for (k, v) in moto.env() {
            cmd.env(k, v);
        }
    };
    let mut serve = la3d();
    serve
        .args([
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--data-root",
            "s3://la3d/coco",
        ])
        .arg("--db")
        .arg(format!("sqlite://{}", dir.join("store.sqlite").display()));
    with_env(&mut serve);
    let (_server, line) = start(&mut serve);
    let base = line.strip_prefix("listening on ").unwrap().to_string();
    let api = Client::new(&base, None).unwrap();
    let outside = api
        .submit(&SubmitDataset::new(
            "outside",
            "s3://elsewhere/coco/instances.json",
            "s3://elsewhere/coco/images",
        ))
        .await
        .unwrap_err();
    assert_eq!(outside.code(), Some("path_outside_roots"), "{outside}");
    let id = submit_bucket(&api, "bucket-4", "s3://la3d/coco/val").await;
    let mut work = la3d();
    work.args(["work", "--coordinator", &base, "--slots", "2"])
        .arg("--object-cache-dir")
        .arg(dir.join("object-cache"));
    with_env(&mut work);
    let (mut worker, _) = start(&mut work);
    wait_for(
        "the dataset to finish",
        Duration::from_secs(120),
        || async { api.progress(id).await.unwrap().state == DatasetState::Done },
    )
    .await;
    worker.terminate();
    let exported: Value = serde_json::from_slice(&api.export_bytes(id).await.unwrap()).unwrap();
    assert!(
        !exported["annotations"].as_array().unwrap().is_empty(),
        "no boxes"
    );
    // The coordinator draws an image of the bucket.
    let image = exported["images"][0]["coco_image_id"].as_i64().unwrap();
    let overlay = reqwest::get(format!(
        "{base}/v1/datasets/{id}/images/{image}/overlay.png"
    ))
    .await
    .unwrap();
    assert_eq!(overlay.status(), 200);
    assert!(overlay.bytes().await.unwrap().starts_with(b"\x89PNG"));
    assert_eq!(without_timings(exported), without_timings(labelled));
    let unlabelled = api.unlabelled(id).await.unwrap().objects;
    let named: Vec<_> = unlabelled
        .iter()
        .filter(|o| {
            let folder = format!("s3://la3d/coco/val/{mesh_folder}: ");
            o.code == "no_mesh"
                && o.detail["message"]
                    .as_str()
                    .is_some_and(|m| m.starts_with(&folder))
        })
        .collect();
    assert_eq!(named.len(), 1, "{unlabelled:?}");
    // The export written into the bucket by `la3d review export`, streamed up as it comes,
    // is the coordinator's export.
    let mut export = la3d();
    export
        .args(["review", "export", "--pseudo", "--coordinator", &base])
        .args(["--dataset", &id.to_string()])
        .args(["--out", "s3://la3d/exports/bucket-4.json"]);
    with_env(&mut export);
    let done = export.output().unwrap();
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
    let mut expected = Vec::new();
    api.export_labels_into(id, la3d_api::client::Labels::Pseudo, &mut expected)
        .await
        .unwrap();
    let options: Vec<(String, String)> = moto
        .env()
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
    let written = std::thread::spawn(move || {
        la3d_data::DataPlane::new(None)
            .unwrap()
            .with_s3_options(options)
            .read("s3://la3d/exports/bucket-4.json")
            .unwrap()
    })
    .join()
    .unwrap();
    assert!(written == expected, "the bucket's export differs");
    // Each object read once from the bucket: the cache holds one file per object fetched,
    // and an image's camera file, read by its scene and each of its objects, is among them.
    let cached = std::fs::read_dir(dir.join("object-cache")).unwrap().count();
    assert!(
        cached > 0 && cached <= uploaded,
        "{cached} cached of {uploaded}"
    );
}

/// `la3d label` on a dataset that lives only in a bucket (its COCO file, images and
/// artifacts given as s3:// URLs) writes the boxes it writes from the local copy, serves
/// repeated reads from its cache, and says what it fetched.
#[test]
fn label_reads_a_dataset_in_a_bucket() {
    use la3d_testkit::s3::Moto;
    let Some(moto) = Moto::start() else {
        return;
    };
    let dir = temp_dir("label-bucket");
    let data = dir.join("data");
    synth(&data, 4, 43);
    moto.create_bucket("la3d");
    moto.upload_dir("la3d", "val", &data);
    let local = label_into(&data, &dir.join("local.json"));
    let out = dir.join("bucket.json");
    let mut label = la3d();
    label
        .args(["label", "--coco", "s3://la3d/val/instances.json"])
        .args(["--images", "s3://la3d/val/images"])
        .args(["--artifacts", "s3://la3d/val/artifacts"])
        .arg("--object-cache-dir")
        .arg(dir.join("cache"))
        .arg("--out")
        .arg(&out)
        .args(["--quiet", "--workers", "2"]);
    for (k, v) in moto.env() {
        label.env(k, v);
    }
    let run = label.output().unwrap();
    let text = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let bucket: Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    assert!(!local["annotations"].as_array().unwrap().is_empty());
    assert_eq!(without_timings(bucket), without_timings(local));
    let row = |name: &str| -> f64 {
        text.lines()
            .find(|l| l.trim_start().starts_with(name))
            .and_then(|l| l.split_whitespace().last())
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("no row {name:?} in {text}"))
    };
    // An image's depth is read by its scene and by each of its objects: the later reads
    // come from the cache.
    assert!(row("object store fetches") > 0.0, "{text}");
    assert!(row("object cache hits") > 0.0, "{text}");
    // The Omni3D file is read before any job, from the local file system: a URL is named.
    let refused = la3d()
        .args(["label", "--omni3d", "s3://la3d/val/omni3d.json", "--out"])
        .arg(dir.join("x.json"))
        .output()
        .unwrap();
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("must be a local path"));
    // So is --out, which has the run's state beside it: the refusal says where to go.
    let refused = la3d()
        .args(["label", "--coco", "s3://la3d/val/instances.json"])
        .args(["--images", "s3://la3d/val/images"])
        .args(["--out", "s3://la3d/val/boxes.json"])
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success());
    assert!(
        said.contains("--out s3://la3d/val/boxes.json: must be a local path")
            && said.contains("la3d review export"),
        "{said}"
    );
}

/// A bucket behind a CA of the deployment's own (`LA3D_OBJECT_STORE_CA`): `la3d label`
/// reads it over HTTPS, and without the CA it stops before any job, naming the certificate.
#[test]
fn label_trusts_the_object_store_ca_the_deployment_names() {
    use la3d_testkit::s3::Moto;
    use la3d_testkit::tls::{TestCa, TlsFront};
    let Some(moto) = Moto::start() else {
        return;
    };
    let dir = temp_dir("label-bucket-ca");
    let data = dir.join("data");
    synth(&data, 2, 44);
    moto.create_bucket("la3d");
    moto.upload_dir("la3d", "val", &data);
    let ca = TestCa::create(&dir.join("ca"), &["localhost"]);
    let front = TlsFront::start(moto.port, &ca);
    let label = |ca_file: Option<&std::path::Path>, out: &std::path::Path| {
        let mut label = la3d();
        label
            .args(["label", "--coco", "s3://la3d/val/instances.json"])
            .args(["--images", "s3://la3d/val/images"])
            .args(["--artifacts", "s3://la3d/val/artifacts"])
            .arg("--out")
            .arg(out)
            .args(["--quiet", "--workers", "1"])
            .env_remove("AWS_CA_BUNDLE")
            .env_remove("LA3D_OBJECT_STORE_CA");
        for (k, v) in moto.env() {
            label.env(k, v);
        }
        label
            .env("AWS_ENDPOINT", format!("https://localhost:{}", front.port))
            .env("AWS_ALLOW_HTTP", "false");
        if let Some(file) = ca_file {
            label.env("LA3D_OBJECT_STORE_CA", file);
        }
        label.output().unwrap()
    };
    let out = dir.join("over-tls.json");
    let run = label(Some(&ca.ca), &out);
    assert!(
        run.status.success(),
        "{}{}",
        String::from_utf8_lossy(&run.stdout),
        String::from_utf8_lossy(&run.stderr)
    );
    let local = label_into(&data, &dir.join("local.json"));
    let over_tls: Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    assert_eq!(without_timings(over_tls), without_timings(local));
    let refused = label(None, &dir.join("refused.json"));
    let said = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success());
    assert!(said.contains("invalid peer certificate"), "{said}");
    let refused = label(Some(&dir.join("no-such-ca.pem")), &dir.join("refused.json"));
    let said = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success());
    assert!(
        said.contains("LA3D_OBJECT_STORE_CA") && said.contains("no-such-ca.pem"),
        "{said}"
    );
}

/// The worker reaches the bucket through a proxy that throttles (503 SlowDown) and cuts
/// answers halfway, and then answers `NoSuchBucket` to everything, as if the bucket were
/// deleted mid-run. Throttled and cut requests are retried; once the bucket is "gone" the
/// jobs die naming it (no object is recorded as answered: its files are not "missing",
/// even where a HEAD's bodiless 404 cannot say why); when it is back, retrying the dead
/// jobs labels the rest, and the export is `la3d label`'s: nothing lost, nothing doubled.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bucket_that_throttles_cuts_and_vanishes_loses_nothing() {
    use la3d_testkit::s3::{Fault, FaultProxy, Moto};
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;
    let Some(moto) = Moto::start() else {
        return;
    };
    let dir = temp_dir("flaky-bucket");
    let data = dir.join("data");
    synth(&data, 6, 31);
    moto.create_bucket("la3d");
    moto.upload_dir("la3d", "val", &data);
    let labelled = label_into(&data, &dir.join("label.json"));
    let gone = Arc::new(AtomicBool::new(false));
    let vanish = gone.clone();
    let proxy = FaultProxy::start(
        &moto,
        Arc::new(move |_: &str, n: usize| {
            // From request 40 on (some jobs done by then) the bucket is gone, until the
            // test brings it back.
            if n == 40 {
                vanish.store(true, Ordering::SeqCst);
            }
            if vanish.load(Ordering::SeqCst) {
                Fault::NoSuchBucket
            } else if n % 5 == 2 {
                Fault::SlowDown
            } else if n % 7 == 4 {
                Fault::Cut
            } else {
                Fault::Pass
            }
        }),
    );
    let mut serve = la3d();
    serve
        .args([
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--data-root",
            "s3://la3d",
        ])
        .args(["--max-attempts", "2", "--retry-base-ms", "50"])
        .arg("--db")
        .arg(format!("sqlite://{}", dir.join("store.sqlite").display()));
    for (k, v) in moto.env() {
        serve.env(k, v);
    }
    let (_server, line) = start(&mut serve);
    let base = line.strip_prefix("listening on ").unwrap().to_string();
    let api = Client::new(&base, None).unwrap();
    let id = submit_bucket(&api, "flaky-6", "s3://la3d/val").await;
    let mut work = la3d();
    work.args(["work", "--coordinator", &base, "--slots", "2"])
        .args(["--object-cache-mib", "0"]);
    for (k, v) in proxy.env(&moto) {
        work.env(k, v);
    }
    let (mut worker, _) = start(&mut work);
    wait_for(
        "jobs to die on the gone bucket",
        Duration::from_secs(180),
        || async {
            let p = api.progress(id).await.unwrap();
            gone.load(Ordering::SeqCst) && p.state == DatasetState::Done
        },
    )
    .await;
    let failures = api.failures(id).await.unwrap();
    assert!(failures.total > 0, "no job died while the bucket was gone");
    let text = serde_json::to_string(&failures).unwrap();
    assert!(
        text.contains("NoSuchBucket") && text.contains("s3://la3d/val/"),
        "{text}"
    );
    // Past request 40 the flag is the test's: the bucket is back, still throttling and
    // cutting (a scene that meets them fails transiently and runs again).
    gone.store(false, Ordering::SeqCst);
    api.retry_failed(id, None).await.unwrap();
    let boxes = labelled["annotations"].as_array().unwrap().len();
    // Progress answers may be cached for a second: done is read off the export itself.
    wait_for("the retried jobs", Duration::from_secs(180), || async {
        let export: Value = serde_json::from_slice(&api.export_bytes(id).await.unwrap()).unwrap();
        api.failures(id).await.unwrap().total == 0
            && export["annotations"].as_array().map_or(0, Vec::len) == boxes
    })
    .await;
    worker.terminate();
    assert_eq!(api.failures(id).await.unwrap().total, 0);
    let exported: Value = serde_json::from_slice(&api.export_bytes(id).await.unwrap()).unwrap();
    assert_eq!(without_timings(exported), without_timings(labelled));
    assert!(proxy.faults.load(Ordering::SeqCst) > 10);
}
