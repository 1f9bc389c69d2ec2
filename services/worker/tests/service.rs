//! Coordinator and real workers over HTTP, on SQLite and on PostgreSQL: a synthetic
//! dataset labelled end to end, and the lease rules with jobs longer than their lease,
//! workers cut off, cancelled datasets, drains and a coordinator that goes away.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
use la3d_testkit::{wait_for, without_timings};

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

use la3d_coordinator::testing::{spawn_app, spawn_app_on, TestApp};
use la3d_coordinator::Config;
use la3d_formats::coco::parse_instances;
use la3d_formats::selection::SelectionRules;
use la3d_models::ModelCatalogue;
use la3d_pipeline::run::label_dataset;
use la3d_pipeline::PipelineConfig;
use la3d_store::{Backend, JobKind, JobState, NewDataset, NewJob, Queue, Reports};
use la3d_synth::Profile;
use la3d_worker::{Client, ClientError, Tally, WorkerConfig};
use serde_json::{json, Value};
use tokio::sync::oneshot;

use la3d_testkit::temp_dir;

fn synth(dir: &Path, images: usize, seed: u64) {
    la3d_testkit::synth_into(dir, images, seed, Profile::Realistic);
}

type WorkerHandle = (
    oneshot::Sender<()>,
    tokio::task::JoinHandle<Result<Tally, ClientError>>,
);

/// A worker in this process; stop it with the returned sender.
fn start_worker(base: &str, slots: usize, kinds: &[&str], grace: Duration) -> WorkerHandle {
    start_worker_with(base, slots, kinds, grace, ModelCatalogue::default())
}

/// A worker in this process running the models configurations of `models`.
fn start_worker_with(
    base: &str,
    slots: usize,
    kinds: &[&str],
    grace: Duration,
    models: ModelCatalogue,
) -> WorkerHandle {
    let (tx, rx) = oneshot::channel::<()>();
    let config = WorkerConfig {
        slots,
        kinds: kinds.iter().filter_map(|k| JobKind::parse(k)).collect(),
        grace,
        idle_poll: Duration::from_millis(20),
        models: std::sync::Arc::new(models),
        ..WorkerConfig::new(base)
    };
    let handle = tokio::spawn(la3d_worker::run(config, async {
        let _ = rx.await;
    }));
    (tx, handle)
}

async fn get_json(app: &TestApp, path: &str) -> Value {
    reqwest::get(app.url(path))
        .await
        .unwrap()
        .json()
        .await
        .unwrap()
}

async fn progress(app: &TestApp, id: i64) -> Value {
    get_json(app, &format!("/v1/datasets/{id}")).await
}

/// Waits until dataset `id` is done; its progress then.
async fn wait_done(app: &TestApp, id: i64, what: &str, timeout: Duration) -> Value {
    wait_for(what, timeout, || async {
        progress(app, id).await["state"] == "done"
    })
    .await;
    progress(app, id).await
}

async fn noop_dataset(app: &TestApp, jobs: &[Value]) -> i64 {
    noop_dataset_named(app, "noops", jobs, 5).await
}

async fn noop_dataset_named(app: &TestApp, name: &str, jobs: &[Value], attempts: i64) -> i64 {
    noop_dataset_with_spec(app, name, json!({}), jobs, attempts).await
}

/// No-op jobs under a dataset whose inputs are in a bucket (nothing is read: a no-op has
/// no files), so a worker treats them as it treats a bucket's jobs.
async fn bucket_noop_dataset(app: &TestApp, name: &str, jobs: &[Value]) -> i64 {
    let spec = la3d_pipeline::jobs::DatasetSpec {
        coco: "s3://bucket/instances.json".into(),
        images: "s3://bucket/images".into(),
        artifacts: Some("s3://bucket/artifacts".into()),
        scene_cache: None,
        models: None,
        pipeline: PipelineConfig::default(),
        selection: SelectionRules::default(),
    };
    noop_dataset_with_spec(app, name, serde_json::to_value(spec).unwrap(), jobs, 5).await
}

async fn noop_dataset_with_spec(
    app: &TestApp,
    name: &str,
    spec: Value,
    jobs: &[Value],
    attempts: i64,
) -> i64 {
    let new = NewDataset {
        name: name.into(),
        spec,
        images_total: 0,
        objects_total: 0,
        jobs: jobs
            .iter()
            .enumerate()
            .map(|(i, payload)| NewJob {
                kind: JobKind::Noop,
                image_key: i as i64,
                image_id: 0,
                annotation_id: None,
                payload: payload.clone().into(),
            })
            .collect(),
        skipped: Vec::new(),
        max_attempts: attempts,
    };
    app.store
        .create_dataset(&new, la3d_coordinator::now_ms())
        .await
        .unwrap()
        .id
}

/// Submits a dataset and returns its id.
async fn submit_dataset(app: &TestApp, body: &Value) -> i64 {
    let answer: Value = reqwest::Client::new()
        .post(app.url("/v1/datasets"))
        .json(body)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    answer["id"].as_i64().unwrap_or_else(|| panic!("{answer}"))
}

async fn counters(app: &TestApp) -> BTreeMap<String, i64> {
    app.store.counters().await.unwrap().into_iter().collect()
}

fn quick_leases(lease_ms: i64) -> Config {
    Config {
        lease_ms,
        reap_interval_ms: 25,
        retry_base_ms: 10,
        ..Config::default()
    }
}

async fn workers_over_http_label_a_dataset_as_the_in_process_run_does(backend: Backend) {
    let dir = temp_dir("label");
    synth(&dir, 8, 11);
    let Some(app) = spawn_app(
        backend,
        Config {
            data_roots: vec![dir.to_path_buf()],
            ..Config::default()
        },
    )
    .await
    else {
        return;
    };
    let id = submit_dataset(
        &app,
        &json!({
            "name": "synthetic",
            "coco": dir.join("instances.json"),
            "images": dir.join("images"),
            "artifacts": dir.join("artifacts"),
        }),
    )
    .await;
    let workers: Vec<_> = (0..3)
        .map(|_| start_worker(&app.base, 2, &["scene", "object"], Duration::from_secs(5)))
        .collect();
    wait_done(&app, id, "the dataset to finish", Duration::from_secs(120)).await;
    let mut completed = 0;
    for (stop, handle) in workers {
        let _ = stop.send(());
        completed += handle.await.unwrap().unwrap().completed;
    }
    let p = progress(&app, id).await;
    let jobs = p["jobs"].as_object().unwrap();
    let total_jobs: i64 = jobs
        .values()
        .flat_map(|by_state| by_state.as_object().unwrap().values())
        .map(|n| n.as_i64().unwrap())
        .sum();
    assert_eq!(
        completed as i64, total_jobs,
        "every job ran exactly once: {p}"
    );
    let no_box: i64 = p["no_box"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_i64().unwrap())
        .sum();
    assert_eq!(
        p["boxes"].as_i64().unwrap() + no_box,
        p["selected"].as_i64().unwrap(),
        "every selected object has one box or one reason: {p}"
    );
    assert!(p["stage_ms"]["object"]["count"].as_u64().unwrap() > 0);
    let unlabelled: Value = reqwest::get(app.url(&format!("/v1/datasets/{id}/unlabelled")))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let objects = unlabelled["objects"].as_array().unwrap();
    assert_eq!(
        objects.len() as i64 + p["boxes"].as_i64().unwrap(),
        p["objects_total"].as_i64().unwrap(),
        "every object has a box or a listed reason"
    );
    assert!(objects
        .iter()
        .all(|o| o["code"].is_string() && o["image_id"].as_i64() > Some(0)));
    assert!(p["stage_ms"]["scene"]["p50"].as_f64().unwrap() > 0.0);

    let exported: Value = reqwest::get(app.url(&format!("/v1/datasets/{id}/export")))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let coco = parse_instances(
        "instances.json",
        &std::fs::read(dir.join("instances.json")).unwrap(),
    )
    .unwrap();
    let (direct, _) = label_dataset(
        &coco,
        &la3d_pipeline::jobs::Sources::artifacts(&dir.join("artifacts")),
        &SelectionRules::default(),
        &PipelineConfig::default(),
    );
    let direct = serde_json::to_value(&direct).unwrap();
    assert!(!direct["annotations"].as_array().unwrap().is_empty());

    // The dashboard's endpoints: the worst boxes are the lowest scores of the export, each
    // overlay is its image with boxes drawn, and the minutes add up to the jobs.
    let worst: Value = reqwest::get(app.url(&format!("/v1/datasets/{id}/worst?limit=3")))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let mut scores: Vec<f64> = exported["annotations"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["score"].as_f64().unwrap())
        .collect();
    scores.sort_by(f64::total_cmp);
    let got: Vec<f64> = worst["boxes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b["score"].as_f64().unwrap())
        .collect();
    assert_eq!(got, scores[..3].to_vec());
    let first = &worst["boxes"][0];
    let png = reqwest::get(app.url(first["overlay"].as_str().unwrap()))
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    let drawn = image::load_from_memory(&png).unwrap().to_rgb8();
    let image_record = exported["images"]
        .as_array()
        .unwrap()
        .iter()
        .find(|i| i["coco_image_id"] == first["image_id"])
        .unwrap();
    let photo = image::open(
        dir.join("images")
            .join(image_record["file_path"].as_str().unwrap()),
    )
    .unwrap()
    .to_rgb8();
    assert_eq!(drawn.dimensions(), photo.dimensions());
    let changed = drawn
        .pixels()
        .zip(photo.pixels())
        .filter(|(a, b)| a != b)
        .count();
    assert!(
        changed > 200,
        "the box drawn over the photo: {changed} pixels changed"
    );
    // The whole image's overlay draws every box of it: at least as much as the one box.
    let all = reqwest::get(app.url(first["image_overlay"].as_str().unwrap()))
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    let all = image::load_from_memory(&all).unwrap().to_rgb8();
    let changed_all = all
        .pixels()
        .zip(photo.pixels())
        .filter(|(a, b)| a != b)
        .count();
    let boxes_in_image = exported["annotations"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|a| a["image_id"] == image_record["id"])
        .count();
    assert!(changed_all >= changed, "{changed_all} < {changed}");
    if boxes_in_image > 1 {
        assert!(changed_all > changed, "more boxes, more pixels");
    }
    let minutes: Value = reqwest::get(app.url(&format!("/v1/datasets/{id}/throughput?minutes=10")))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let finished: i64 = minutes["points"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["jobs"].as_i64().unwrap())
        .sum();
    assert_eq!(finished, total_jobs);
    let page = reqwest::get(app.url("/"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(page.contains("/v1/datasets") && page.contains("retry-failed"));
    assert_eq!(without_timings(exported), without_timings(direct));
    app.stop().await;
    std::fs::remove_dir_all(&dir).unwrap();
}

async fn heartbeats_carry_a_job_longer_than_its_lease(backend: Backend) {
    // Heartbeats every 333 ms keep a 1 s lease over a 2.5 s job, with slack for a loaded
    // machine; without them the lease would lapse twice over.
    let Some(app) = spawn_app(backend, quick_leases(1000)).await else {
        return;
    };
    let id = noop_dataset(&app, &[json!({"sleep_ms": 2500})]).await;
    let (stop, handle) = start_worker(&app.base, 1, &["noop"], Duration::from_secs(5));
    wait_done(&app, id, "the long job", Duration::from_secs(20)).await;
    let _ = stop.send(());
    assert_eq!(handle.await.unwrap().unwrap().completed, 1);
    let c = counters(&app).await;
    assert_eq!((c["attempts"], c["lease_expiries"]), (1, 0), "{c:?}");
}

async fn a_worker_cut_off_past_its_lease_gets_409_and_the_result_is_the_other_workers(
    backend: Backend,
) {
    let Some(app) = spawn_app(backend, quick_leases(200)).await else {
        return;
    };
    let id = noop_dataset(&app, &[json!({})]).await;
    let cut_off = Client::new(&app.base, None).unwrap();
    let claimed = cut_off
        .claim(&la3d_api::ClaimBody {
            worker: "cut-off".into(),
            kinds: vec![JobKind::Noop],
            max: 1,
        })
        .await
        .unwrap();
    let job = &claimed.jobs[0];
    // No heartbeats: the lease lapses, the reaper requeues the job, a real worker runs it.
    wait_for(
        "the lease to be reaped",
        Duration::from_secs(10),
        || async { counters(&app).await["lease_expiries"] == 1 },
    )
    .await;
    let (stop, handle) = start_worker(&app.base, 1, &["noop"], Duration::from_secs(5));
    wait_done(&app, id, "the rescue", Duration::from_secs(10)).await;
    let _ = stop.send(());
    assert_eq!(handle.await.unwrap().unwrap().completed, 1);
    let late = cut_off
        .complete(
            job.id,
            &la3d_api::CompleteBody {
                token: job.lease_token.clone(),
                success: la3d_api::JobSuccess {
                    outcome: "late".into(),
                    result: json!({"from": "cut-off"}),
                    stage_ms: BTreeMap::new(),
                    score: None,
                },
            },
        )
        .await;
    assert!(matches!(&late, Err(e) if e.is_lease_lost()), "{late:?}");
    let rows = app
        .store
        .results_page(id, JobKind::Noop, 0, 10)
        .await
        .unwrap();
    assert_eq!(rows.len(), 1);
    assert_eq!(
        (rows[0].outcome.as_str(), &rows[0].result),
        ("ok", &Value::Null)
    );
    assert_eq!(counters(&app).await["stale_results"], 1);
}

async fn a_cancel_reaches_a_running_worker_through_its_heartbeat(backend: Backend) {
    let Some(app) = spawn_app(backend, quick_leases(1500)).await else {
        return;
    };
    let id = noop_dataset(&app, &[json!({"sleep_ms": 4000}), json!({})]).await;
    let (stop, handle) = start_worker(&app.base, 1, &["noop"], Duration::from_secs(5));
    wait_for("the job to run", Duration::from_secs(10), || async {
        !app.store.running_by_worker().await.unwrap().is_empty()
    })
    .await;
    let cancelled: Value = reqwest::Client::new()
        .post(app.url(&format!("/v1/datasets/{id}/cancel")))
        .json(&json!({}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(cancelled["jobs"], 2);
    // The next heartbeat (every 500 ms) brings the news, which frees the worker's one slot:
    // a job submitted now runs only once the worker knows (or, were the news lost, after
    // the cancelled job's 4 s, which then counts as completed).
    let after = noop_dataset_named(&app, "after-the-cancel", &[json!({})], 5).await;
    wait_done(
        &app,
        after,
        "the job after the cancel",
        Duration::from_secs(20),
    )
    .await;
    let _ = stop.send(());
    let tally = handle.await.unwrap().unwrap();
    assert_eq!((tally.cancelled, tally.completed), (1, 1), "{tally:?}");
    assert_eq!(progress(&app, id).await["state"], "cancelled");
}

async fn cancel(app: &TestApp, id: i64) {
    let answer = reqwest::Client::new()
        .post(app.url(&format!("/v1/datasets/{id}/cancel")))
        .json(&json!({}))
        .send()
        .await
        .unwrap();
    assert_eq!(answer.status().as_u16(), 200);
}

/// A cancelled job whose work does not look at the stop flag (`busy_ms`, a stage deep in
/// one computation) keeps its slot until the work ends: with one slot, the next dataset's
/// job waits for it, so `--slots` bounds the CPU. Before, the worker claimed again at once.
async fn a_stopped_job_holds_its_slot_until_its_work_ends(backend: Backend) {
    let Some(app) = spawn_app(backend, quick_leases(1500)).await else {
        return;
    };
    let busy = noop_dataset_named(&app, "busy", &[json!({"busy_ms": 3000})], 5).await;
    let (stop, handle) = start_worker(&app.base, 1, &["noop"], Duration::from_secs(5));
    wait_for("the busy job to run", Duration::from_secs(10), || async {
        !app.store.running_by_worker().await.unwrap().is_empty()
    })
    .await;
    let started = std::time::Instant::now();
    let next = noop_dataset_named(&app, "next", &[json!({})], 5).await;
    cancel(&app, busy).await;
    wait_done(&app, next, "the next job", Duration::from_secs(20)).await;
    let waited = started.elapsed();
    assert!(
        waited > Duration::from_millis(2500),
        "the next job ran {waited:?} after the cancel, while the busy one still ran"
    );
    let _ = stop.send(());
    let tally = handle.await.unwrap().unwrap();
    assert_eq!((tally.cancelled, tally.completed), (1, 1), "{tally:?}");
}

/// The stop flag reaches work that looks at it (`sleep_ms`, as the stages do between
/// models): a cancel ends a 20-second job within a heartbeat or two, and the slot is free.
async fn a_cancel_stops_the_work_itself(backend: Backend) {
    let Some(app) = spawn_app(backend, quick_leases(1500)).await else {
        return;
    };
    let long = noop_dataset_named(&app, "long", &[json!({"sleep_ms": 20_000})], 5).await;
    let (stop, handle) = start_worker(&app.base, 1, &["noop"], Duration::from_secs(5));
    wait_for("the long job to run", Duration::from_secs(10), || async {
        !app.store.running_by_worker().await.unwrap().is_empty()
    })
    .await;
    let started = std::time::Instant::now();
    let next = noop_dataset_named(&app, "next", &[json!({})], 5).await;
    cancel(&app, long).await;
    wait_done(&app, next, "the next job", Duration::from_secs(10)).await;
    assert!(
        started.elapsed() < Duration::from_secs(5),
        "{:?}",
        started.elapsed()
    );
    let _ = stop.send(());
    let tally = handle.await.unwrap().unwrap();
    assert_eq!((tally.cancelled, tally.completed), (1, 1), "{tally:?}");
}

/// A stage past the worker's time limit fails as `timed_out` with the limit named, runs
/// again, and is dead after its attempts, with the reason where users look (`/failures`).
async fn a_job_past_its_time_limit_fails_with_the_reason(backend: Backend) {
    let Some(app) = spawn_app(backend, quick_leases(5000)).await else {
        return;
    };
    let id = noop_dataset_named(&app, "slow", &[json!({"busy_ms": 800})], 2).await;
    let (tx, rx) = oneshot::channel::<()>();
    let config = WorkerConfig {
        slots: 1,
        kinds: vec![JobKind::Noop],
        idle_poll: Duration::from_millis(20),
        job_timeout: Duration::from_millis(300),
        ..WorkerConfig::new(&app.base)
    };
    let handle = tokio::spawn(la3d_worker::run(config, async {
        let _ = rx.await;
    }));
    wait_for("the job to die", Duration::from_secs(30), || async {
        progress(&app, id).await["failed"]
            .as_object()
            .is_some_and(|d| d.contains_key("timed_out"))
    })
    .await;
    let failures = get_json(&app, &format!("/v1/datasets/{id}/failures")).await;
    let text = failures.to_string();
    assert!(
        text.contains("timed_out") && text.contains("time limit of 0.3 s"),
        "{text}"
    );
    let _ = tx.send(());
    let tally = handle.await.unwrap().unwrap();
    assert_eq!(tally.failed, 2, "{tally:?}");
}

async fn a_drained_worker_hands_back_what_it_could_not_finish(backend: Backend) {
    let Some(app) = spawn_app(backend, quick_leases(5000)).await else {
        return;
    };
    let id = noop_dataset(&app, &[json!({"sleep_ms": 1500})]).await;
    let (stop, handle) = start_worker(&app.base, 1, &["noop"], Duration::from_millis(100));
    wait_for("the job to run", Duration::from_secs(10), || async {
        !app.store.running_by_worker().await.unwrap().is_empty()
    })
    .await;
    let _ = stop.send(());
    let tally = handle.await.unwrap().unwrap();
    assert_eq!(tally.released, 1, "{tally:?}");
    // Back in the queue at once (after a short backoff), not after the 5 s lease.
    let p = progress(&app, id).await;
    assert_eq!(p["jobs"]["noop"]["available"], 1, "{p}");
    let (stop, handle) = start_worker(&app.base, 1, &["noop"], Duration::from_secs(5));
    wait_done(&app, id, "the rerun", Duration::from_secs(10)).await;
    let _ = stop.send(());
    assert_eq!(handle.await.unwrap().unwrap().completed, 1);
}

/// The leases a worker holds now.
async fn leases_of(app: &TestApp) -> i64 {
    app.store
        .running_by_worker()
        .await
        .unwrap()
        .iter()
        .map(|(_, n)| n)
        .sum()
}

/// On a bucket's dataset a worker holds a job ahead of its one slot, whose files it would
/// fetch meanwhile; the job ahead gets its time limit only once it runs (the limit of
/// 0.6 s is shorter than its wait and run together), and at a drain it goes back at once
/// while the running one has its grace. On local files it holds no more than its slots.
async fn a_worker_holds_jobs_ahead_only_for_a_bucket(backend: Backend) {
    let Some(app) = spawn_app(backend, quick_leases(5000)).await else {
        return;
    };
    let run = |job_timeout: Duration| {
        let (tx, rx) = oneshot::channel::<()>();
        let config = WorkerConfig {
            slots: 1,
            kinds: vec![JobKind::Noop],
            idle_poll: Duration::from_millis(20),
            job_timeout,
            grace: Duration::from_secs(10),
            ..WorkerConfig::new(&app.base)
        };
        let handle = tokio::spawn(la3d_worker::run(config, async {
            let _ = rx.await;
        }));
        (tx, handle)
    };
    let jobs = vec![json!({"sleep_ms": 400}); 3];
    let limit = Duration::from_millis(600);
    let bucket = bucket_noop_dataset(&app, "bucket", &jobs).await;
    let (stop, handle) = run(limit);
    wait_for("a job held ahead", Duration::from_secs(10), || async {
        leases_of(&app).await == 2
    })
    .await;
    wait_done(&app, bucket, "the bucket's jobs", Duration::from_secs(20)).await;
    let _ = stop.send(());
    let tally = handle.await.unwrap().unwrap();
    assert_eq!((tally.completed, tally.failed), (3, 0), "{tally:?}");

    let local = noop_dataset_named(&app, "local", &jobs, 5).await;
    let (stop, handle) = run(limit);
    let mut most = 0;
    while progress(&app, local).await["state"] != "done" {
        most = most.max(leases_of(&app).await);
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let _ = stop.send(());
    assert_eq!(handle.await.unwrap().unwrap().completed, 3);
    assert_eq!(
        most, 1,
        "a worker of one slot held {most} local jobs at once"
    );

    let drained = bucket_noop_dataset(&app, "drained", &vec![json!({"sleep_ms": 1500}); 2]).await;
    let (stop, handle) = run(Duration::from_secs(60));
    wait_for("a job held ahead", Duration::from_secs(10), || async {
        leases_of(&app).await == 2
    })
    .await;
    let _ = stop.send(());
    // The job held ahead is back in the queue while the running one is still running.
    wait_for(
        "the job ahead handed back",
        Duration::from_secs(10),
        || async {
            let counts = app.store.job_counts().await.unwrap();
            let of = |state| {
                counts
                    .iter()
                    .find(|(kind, s, _)| *kind == JobKind::Noop && *s == state)
                    .map_or(0, |c| c.2)
            };
            (of(JobState::Available), of(JobState::Running)) == (1, 1)
        },
    )
    .await;
    let tally = handle.await.unwrap().unwrap();
    assert_eq!((tally.completed, tally.released), (1, 1), "{tally:?}");
    let (stop, handle) = run(Duration::from_secs(60));
    wait_done(
        &app,
        drained,
        "the job handed back",
        Duration::from_secs(20),
    )
    .await;
    let _ = stop.send(());
    assert_eq!(handle.await.unwrap().unwrap().completed, 1);
}

async fn a_worker_reconnects_when_its_coordinator_comes_back(backend: Backend) {
    let Some(app) = spawn_app(backend, Config::default()).await else {
        return;
    };
    let id = noop_dataset(&app, &[json!({}), json!({})]).await;
    let url = app.database_url.clone();
    let port = app.base.rsplit(':').next().unwrap().to_string();
    let base = app.base.clone();
    app.stop().await;
    // The worker starts while no coordinator listens.
    let (stop, handle) = start_worker(&base, 1, &["noop"], Duration::from_secs(5));
    tokio::time::sleep(Duration::from_millis(700)).await;
    let listener = tokio::net::TcpListener::bind(format!("127.0.0.1:{port}"))
        .await
        .unwrap();
    let app = spawn_app_on(&url, Config::default(), listener).await;
    wait_done(
        &app,
        id,
        "the jobs after reconnecting",
        Duration::from_secs(20),
    )
    .await;
    let _ = stop.send(());
    assert_eq!(handle.await.unwrap().unwrap().completed, 2);
}

async fn two_coordinators_on_one_database_share_the_work(backend: Backend) {
    let Some(first) = spawn_app(backend, Config::default()).await else {
        return;
    };
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let second = spawn_app_on(&first.database_url, Config::default(), listener).await;
    // Twelve jobs that sleep come first, three for each worker's three slots: a worker
    // started when the one before holds its three is sure of a job, however fast the
    // others drain the 288 quick ones (on a loaded machine one could find none left).
    let jobs: Vec<Value> = (0..300)
        .map(|i| {
            if i < 12 {
                json!({"sleep_ms": 2000})
            } else {
                json!({})
            }
        })
        .collect();
    let id = noop_dataset(&first, &jobs).await;
    let mut workers = Vec::new();
    for (k, base) in [&first.base, &second.base, &first.base, &second.base]
        .into_iter()
        .enumerate()
    {
        let (tx, rx) = oneshot::channel::<()>();
        let worker = format!("worker-{k}");
        let config = WorkerConfig {
            slots: 3,
            kinds: vec![JobKind::Noop],
            idle_poll: Duration::from_millis(20),
            id: worker.clone(),
            ..WorkerConfig::new(base)
        };
        let handle = tokio::spawn(la3d_worker::run(config, async {
            let _ = rx.await;
        }));
        workers.push((tx, handle));
        wait_for(
            "the worker to hold a job",
            Duration::from_secs(30),
            || async {
                first
                    .store
                    .running_by_worker()
                    .await
                    .unwrap()
                    .iter()
                    .any(|(w, _)| *w == worker)
            },
        )
        .await;
    }
    wait_done(&second, id, "the jobs", Duration::from_secs(60)).await;
    let mut per_worker = Vec::new();
    for (stop, handle) in workers {
        let _ = stop.send(());
        per_worker.push(handle.await.unwrap().unwrap().completed);
    }
    assert_eq!(
        per_worker.iter().sum::<u64>(),
        300,
        "each job once: {per_worker:?}"
    );
    assert!(
        per_worker.iter().all(|&n| n > 0),
        "both coordinators served: {per_worker:?}"
    );
    assert_eq!(counters(&first).await["stale_results"], 0);
}

/// A model server that is away: each object attempt fails as transient, the queue runs
/// it again after its backoff, and once the server answers the object gets its box; a
/// server that never answers ends the job dead with the model's error, not silently.
async fn a_model_server_that_is_away_delays_objects_and_never_loses_them(backend: Backend) {
    use la3d_testkit::cuboid::{coloured_cuboid, cuboid_pose, write_cuboid_scene};
    use la3d_testkit::kserve::{bytes_output, fp32_output, spawn_kserve, Answer};
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::Arc;

    let dir = temp_dir("models-away");
    let pose = cuboid_pose(30.0, 15.0, la3d_geometry::Vector3::new(0.3, 0.4, 5.0));
    write_cuboid_scene(&dir, &pose);
    let failures_left = Arc::new(AtomicUsize::new(2));
    let left = failures_left.clone();
    let server = spawn_kserve(Arc::new(move |model: &str, _body: &Value| match model {
        "elevation" => {
            if left.load(Ordering::SeqCst) > 0 {
                left.fetch_sub(1, Ordering::SeqCst);
                return Answer::Status(503, "loading weights".into());
            }
            Answer::Outputs(vec![fp32_output("elevation_deg", &[1], &[15.0])])
        }
        "never" => Answer::Status(503, "down for maintenance".into()),
        "mesh" => Answer::Outputs(vec![bytes_output(
            "mesh",
            &la3d_geometry::mesh::mesh_to_glb(&coloured_cuboid()),
        )]),
        other => Answer::Status(404, format!("no model {other}")),
    }));
    // The deployment's two configurations, the same on the coordinator and the worker.
    let remote =
        |model: &str| json!({"backend": "remote", "url": server.url, "model": model, "retries": 0});
    let mut models = ModelCatalogue::default();
    for (name, elevation) in [("flaky", "elevation"), ("down", "never")] {
        let config = json!({"elevation": remote(elevation), "image_to_3d": remote("mesh")});
        models
            .insert(name, serde_json::from_value(config).unwrap())
            .unwrap();
    }
    let Some(app) = spawn_app(
        backend,
        Config {
            data_roots: vec![dir.to_path_buf()],
            max_attempts: 4,
            models: models.clone(),
            ..quick_leases(30_000)
        },
    )
    .await
    else {
        return;
    };
    let submit = |name: &str| {
        json!({
            "name": name,
            "coco": dir.join("instances.json"),
            "images": dir.join("images"),
            "artifacts": dir.join("artifacts"),
            "models": name,
        })
    };
    let (stop, worker) = start_worker_with(
        &app.base,
        1,
        &["scene", "object"],
        Duration::from_secs(5),
        models,
    );
    let id = submit_dataset(&app, &submit("flaky")).await;
    let p = wait_done(&app, id, "the flaky dataset", Duration::from_secs(60)).await;
    assert_eq!(p["boxes"], 1, "{p}");
    assert_eq!(failures_left.load(Ordering::SeqCst), 0);
    // One scene attempt, three object attempts (two refused by the server).
    assert_eq!(counters(&app).await["attempts"], 4);

    let id = submit_dataset(&app, &submit("down")).await;
    let p = wait_done(
        &app,
        id,
        "the dataset whose model is down",
        Duration::from_secs(60),
    )
    .await;
    assert_eq!(p["boxes"], 0, "{p}");
    assert_eq!(p["failed"]["model_error"], 1, "{p}");
    let text = get_json(&app, &format!("/v1/datasets/{id}/failures"))
        .await
        .to_string();
    assert!(
        text.contains("down for maintenance") && text.contains("never at"),
        "{text}"
    );
    stop.send(()).ok();
    worker.await.unwrap().unwrap();
    std::fs::remove_dir_all(&dir).ok();
}

/// A worker runs only what its own catalogue holds: a dataset naming a configuration the
/// worker was not given ends with `unknown_models`, naming what the worker has.
async fn a_worker_runs_only_the_models_configurations_it_was_given(backend: Backend) {
    use la3d_testkit::cuboid::{cuboid_pose, write_cuboid_scene};
    let dir = temp_dir("models-unknown-to-worker");
    write_cuboid_scene(
        &dir,
        &cuboid_pose(30.0, 15.0, la3d_geometry::Vector3::new(0.3, 0.4, 5.0)),
    );
    let mut models = ModelCatalogue::default();
    let remote =
        json!({"elevation": {"backend": "remote", "url": "http://127.0.0.1:9", "model": "e"}});
    models
        .insert("gpu", serde_json::from_value(remote).unwrap())
        .unwrap();
    let Some(app) = spawn_app(
        backend,
        Config {
            data_roots: vec![dir.to_path_buf()],
            models,
            ..quick_leases(30_000)
        },
    )
    .await
    else {
        return;
    };
    let id = submit_dataset(
        &app,
        &json!({
            "name": "gpu only",
            "coco": dir.join("instances.json"),
            "images": dir.join("images"),
            "artifacts": dir.join("artifacts"),
            "models": "gpu",
        }),
    )
    .await;
    let (stop, worker) = start_worker(&app.base, 1, &["scene", "object"], Duration::from_secs(5));
    let p = wait_done(&app, id, "the dataset", Duration::from_secs(60)).await;
    assert_eq!(p["boxes"], 0, "{p}");
    let text = get_json(&app, &format!("/v1/datasets/{id}/failures"))
        .await
        .to_string();
    assert!(
        text.contains("unknown_models") && text.contains("none is configured"),
        "{text}"
    );
    stop.send(()).ok();
    worker.await.unwrap().unwrap();
    std::fs::remove_dir_all(&dir).ok();
}

/// A heartbeat that never answers (a link gone quiet under a pooled connection) must not
/// hold back the result of a job that has finished: the result is posted at once, not
/// after the heartbeat's request timeout (30 s). Against a coordinator of the test's own
/// whose heartbeat route never answers.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_heartbeat_that_never_answers_does_not_hold_back_the_result() {
    use axum::routing::post;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;

    let handed_out = Arc::new(AtomicBool::new(false));
    let (done_tx, done_rx) = tokio::sync::mpsc::unbounded_channel::<()>();
    let (beat_tx, mut beat_rx) = tokio::sync::mpsc::unbounded_channel::<()>();
    let claim = {
        let handed_out = handed_out.clone();
        move || async move {
            let jobs = if handed_out.swap(true, Ordering::SeqCst) {
                vec![]
            } else {
                vec![la3d_api::LeasedJob {
                    id: 7,
                    dataset: 1,
                    kind: JobKind::Noop,
                    attempt: 1,
                    lease_token: "t".into(),
                    lease_expires_ms: i64::MAX,
                    payload: json!({"sleep_ms": 1200}),
                    dataset_spec: json!({}),
                    scene: None,
                }]
            };
            axum::Json(la3d_api::Claimed {
                jobs,
                lease_ms: 60_000,
                heartbeat_ms: 200,
            })
        }
    };
    let app = axum::Router::new()
        .route("/v1/jobs/claim", post(claim))
        .route(
            "/v1/jobs/{id}/heartbeat",
            post(move || {
                let _ = beat_tx.send(());
                std::future::pending::<axum::Json<Value>>()
            }),
        )
        .route(
            "/v1/jobs/{id}/complete",
            post(move || {
                let _ = done_tx.send(());
                async { axum::http::StatusCode::NO_CONTENT }
            }),
        );
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let base = format!("http://{}", listener.local_addr().unwrap());
    tokio::spawn(async move { axum::serve(listener, app).await });
    let (stop, handle) = start_worker(&base, 1, &["noop"], Duration::from_secs(5));
    // The first heartbeat hangs while the job still runs.
    tokio::time::timeout(Duration::from_secs(10), beat_rx.recv())
        .await
        .expect("a heartbeat was sent");
    let started = std::time::Instant::now();
    let mut done_rx = done_rx;
    let posted = tokio::time::timeout(Duration::from_secs(20), done_rx.recv()).await;
    assert!(
        posted.is_ok(),
        "the result was not posted within 20 s of a hanging heartbeat ({:?})",
        started.elapsed()
    );
    let _ = stop.send(());
    let tally = handle.await.unwrap().unwrap();
    assert_eq!(tally.completed, 1, "{tally:?}");
}

macro_rules! on_both_backends {
    ($($case:ident),* $(,)?) => {
        mod sqlite {
            $(
                #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
                async fn $case() {
                    super::$case(la3d_store::Backend::Sqlite).await;
                }
            )*
        }
        mod postgres {
            $(
                #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
                async fn $case() {
                    super::$case(la3d_store::Backend::Postgres).await;
                }
            )*
        }
    };
}

on_both_backends!(
    workers_over_http_label_a_dataset_as_the_in_process_run_does,
    heartbeats_carry_a_job_longer_than_its_lease,
    a_worker_cut_off_past_its_lease_gets_409_and_the_result_is_the_other_workers,
    a_cancel_reaches_a_running_worker_through_its_heartbeat,
    a_stopped_job_holds_its_slot_until_its_work_ends,
    a_cancel_stops_the_work_itself,
    a_job_past_its_time_limit_fails_with_the_reason,
    a_drained_worker_hands_back_what_it_could_not_finish,
    a_worker_holds_jobs_ahead_only_for_a_bucket,
    a_worker_reconnects_when_its_coordinator_comes_back,
    two_coordinators_on_one_database_share_the_work,
    a_model_server_that_is_away_delays_objects_and_never_loses_them,
    a_worker_runs_only_the_models_configurations_it_was_given,
);
