//! One conformance suite, run against every backend: each case is an async fn taking a
//! fresh store, instantiated once per backend by the macro at the bottom.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::collections::BTreeSet;
use std::sync::Arc;

use la3d_store::review::{
    BoxState, ChangeRefused, ClaimOrder, NewReviewBox, NewReviewImage, Review, ReviewBoxRow,
    ReviewTarget, ReviewWrite,
};
use la3d_store::testing::fresh_url;
use la3d_store::{
    Backend, Beat, ClaimRequest, Completion, ErrorDetail, FailOutcome, HeartbeatReply, JobKind,
    JobSuccess, NewDataset, NewJob, Queue, Reports, RetryPolicy, SkippedObject, SqlStore,
    StoreError,
};
use serde_json::json;

const POLICY: RetryPolicy = RetryPolicy {
    base_ms: 1000,
    cap_ms: 60_000,
    jitter: 1.0,
};

/// `images` scene jobs, `per_image` object jobs each, one skipped object.
fn dataset(name: &str, images: i64, per_image: i64) -> NewDataset {
    let mut jobs = Vec::new();
    for image in 0..images {
        jobs.push(NewJob {
            kind: JobKind::Scene,
            image_key: image,
            image_id: image + 1000,
            annotation_id: None,
            payload: json!({"image": image}).into(),
        });
        for k in 0..per_image {
            jobs.push(NewJob {
                kind: JobKind::Object,
                image_key: image,
                image_id: image + 1000,
                annotation_id: Some(image * 100 + k),
                payload: json!({"image": image, "annotation": image * 100 + k}).into(),
            });
        }
    }
    NewDataset {
        name: name.to_string(),
        spec: json!({"coco": "instances.json"}),
        images_total: images,
        objects_total: images * per_image + 1,
        jobs,
        skipped: vec![SkippedObject {
            image_id: 0,
            annotation_id: 9999,
            code: "too_small".into(),
            detail: json!({"area": 3}),
        }],
        max_attempts: 3,
    }
}

fn noops(name: &str, n: i64) -> NewDataset {
    NewDataset {
        name: name.to_string(),
        spec: json!({}),
        images_total: 0,
        objects_total: 0,
        jobs: (0..n)
            .map(|i| NewJob {
                kind: JobKind::Noop,
                image_key: i,
                image_id: 0,
                annotation_id: None,
                payload: json!(null).into(),
            })
            .collect(),
        skipped: Vec::new(),
        max_attempts: 3,
    }
}

fn claim<'a>(worker: &'a str, kinds: &'a [JobKind], max: usize, now_ms: i64) -> ClaimRequest<'a> {
    ClaimRequest {
        worker,
        kinds,
        max,
        lease_ms: 1000,
        now_ms,
    }
}

fn ok(outcome: &str) -> JobSuccess {
    JobSuccess {
        outcome: outcome.to_string(),
        result: json!({"outcome": outcome}),
        stage_ms: [("object".to_string(), 2.5)].into(),
        score: None,
    }
}

fn transient(code: &str) -> ErrorDetail {
    ErrorDetail {
        code: code.into(),
        message: format!("{code} happened"),
        transient: true,
    }
}

async fn count(store: &SqlStore, dataset: i64, kind: JobKind, state: &str) -> i64 {
    store
        .dataset_counts(dataset, 0, 10)
        .await
        .unwrap()
        .jobs
        .iter()
        .filter(|(k, s, _)| *k == kind && s.as_str() == state)
        .map(|(_, _, n)| n)
        .sum()
}

async fn submission_is_idempotent_by_name(store: SqlStore) {
    let a = store
        .create_dataset(&dataset("coco-val", 3, 2), 10)
        .await
        .unwrap();
    assert!(a.created);
    let again = store
        .create_dataset(&dataset("coco-val", 5, 5), 20)
        .await
        .unwrap();
    assert_eq!((again.id, again.created), (a.id, false));
    let row = store.dataset(a.id).await.unwrap();
    assert_eq!(
        (row.images_total, row.objects_total, row.created_ms),
        (3, 7, 10)
    );
    assert_eq!(count(&store, a.id, JobKind::Scene, "available").await, 3);
    assert_eq!(count(&store, a.id, JobKind::Object, "blocked").await, 6);
    let counts = store.dataset_counts(a.id, 0, 10).await.unwrap();
    assert_eq!(counts.skipped, vec![("too_small".to_string(), 1)]);
    assert_eq!(
        store.skipped(a.id).await.unwrap()[0].detail,
        json!({"area": 3})
    );
    assert_eq!(store.datasets().await.unwrap().len(), 1);
    assert_eq!(
        store.dataset_named("coco-val").await.unwrap().map(|d| d.id),
        Some(a.id)
    );
    assert!(store.dataset_named("other").await.unwrap().is_none());
    assert!(matches!(
        store.dataset(a.id + 1).await,
        Err(StoreError::NotFound { .. })
    ));
}

async fn object_jobs_wait_for_their_scene_and_carry_its_result(store: SqlStore) {
    let d = store
        .create_dataset(&dataset("d", 2, 2), 0)
        .await
        .unwrap()
        .id;
    let all = [JobKind::Scene, JobKind::Object];
    let scenes = store.claim(&claim("w1", &all, 10, 1)).await.unwrap();
    assert_eq!(scenes.len(), 2, "only the scene jobs are runnable");
    assert!(scenes
        .iter()
        .all(|j| j.kind == JobKind::Scene && j.attempt == 1));
    assert_eq!(scenes[0].dataset_spec, json!({"coco": "instances.json"}));
    assert!(store
        .claim(&claim("w1", &all, 10, 2))
        .await
        .unwrap()
        .is_empty());
    let first = &scenes[0];
    store
        .complete(
            first.id,
            &first.lease_token,
            &JobSuccess {
                outcome: "ok".into(),
                result: json!({"alignment_scale": 2.0}),
                stage_ms: [("scene".to_string(), 40.0)].into(),
                score: None,
            },
            3,
        )
        .await
        .unwrap();
    let objects = store.claim(&claim("w2", &all, 10, 4)).await.unwrap();
    assert_eq!(objects.len(), 2, "the first image's objects");
    for o in &objects {
        assert_eq!(o.kind, JobKind::Object);
        assert_eq!(o.payload["image"], first.payload["image"]);
        assert_eq!(o.scene, Some(json!({"alignment_scale": 2.0})));
    }
    let counts = store.dataset_counts(d, 0, 10).await.unwrap();
    assert_eq!(counts.stage_ms, vec![("scene".to_string(), 40.0)]);
    assert_eq!(counts.succeeded_since, 1);
}

async fn concurrent_claims_never_hand_out_a_job_twice(store: SqlStore) {
    store.create_dataset(&noops("n", 300), 0).await.unwrap();
    let store = Arc::new(store);
    let mut tasks = Vec::new();
    for w in 0..8 {
        let store = store.clone();
        tasks.push(tokio::spawn(async move {
            let name = format!("w{w}");
            let mut mine = Vec::new();
            loop {
                let got = store
                    .claim(&claim(&name, &[JobKind::Noop], 7, 1))
                    .await
                    .unwrap();
                if got.is_empty() {
                    return mine;
                }
                let tokens: BTreeSet<_> = got.iter().map(|j| j.lease_token.clone()).collect();
                assert_eq!(tokens.len(), 1, "one lease token per claim");
                mine.extend(got.into_iter().map(|j| (j.id, j.lease_token)));
            }
        }));
    }
    let mut ids = Vec::new();
    let mut tokens = BTreeSet::new();
    for t in tasks {
        for (id, token) in t.await.unwrap() {
            ids.push(id);
            tokens.insert(token);
        }
    }
    let unique: BTreeSet<_> = ids.iter().copied().collect();
    assert_eq!(ids.len(), 300, "every job claimed");
    assert_eq!(unique.len(), 300, "no job claimed twice");
    assert!(tokens.len() >= 300 / 7, "a fresh token per claim");
}

async fn heartbeats_keep_a_long_job_and_a_reaped_lease_refuses_its_late_result(store: SqlStore) {
    store.create_dataset(&noops("n", 2), 0).await.unwrap();
    let k = [JobKind::Noop];
    let jobs = store.claim(&claim("slow", &k, 2, 0)).await.unwrap();
    let (long, lost) = (&jobs[0], &jobs[1]);
    // The long job heartbeats every 600 ms with a 1000 ms lease; the other never does.
    for t in [600, 1200, 1800, 2400] {
        let reply = store
            .heartbeat(long.id, &long.lease_token, 1000, t)
            .await
            .unwrap();
        assert_eq!(
            reply,
            HeartbeatReply::Extended {
                lease_expires_ms: t + 1000
            }
        );
        store.reap_expired(&POLICY, t + 1).await.unwrap();
    }
    // Reaped at 1201 ms; back in the queue after the 1000 ms backoff of attempt 1.
    assert!(store
        .claim(&claim("other", &k, 1, 2100))
        .await
        .unwrap()
        .is_empty());
    let rescued = store.claim(&claim("other", &k, 1, 2201)).await.unwrap();
    assert_eq!(rescued.len(), 1);
    assert_eq!((rescued[0].id, rescued[0].attempt), (lost.id, 2));
    assert_ne!(rescued[0].lease_token, lost.lease_token);

    // The cut-off worker comes back: its heartbeat and its result are refused.
    assert!(matches!(
        store
            .heartbeat(lost.id, &lost.lease_token, 1000, 2250)
            .await,
        Err(StoreError::LeaseLost { .. })
    ));
    assert!(matches!(
        store
            .complete(lost.id, &lost.lease_token, &ok("late"), 2300)
            .await,
        Err(StoreError::LeaseLost { .. })
    ));
    store
        .complete(rescued[0].id, &rescued[0].lease_token, &ok("rescuer"), 2450)
        .await
        .unwrap();
    store
        .complete(long.id, &long.lease_token, &ok("long"), 3000)
        .await
        .unwrap();
    let page = store.results_page(1, JobKind::Noop, 0, 10).await.unwrap();
    let outcomes: Vec<_> = page
        .iter()
        .map(|r| (r.job_id, r.outcome.as_str()))
        .collect();
    assert_eq!(outcomes, vec![(long.id, "long"), (lost.id, "rescuer")]);
    let counters: std::collections::BTreeMap<_, _> =
        store.counters().await.unwrap().into_iter().collect();
    assert_eq!(counters["stale_results"], 1);
    assert_eq!(counters["lease_expiries"], 1);
    assert_eq!(counters["attempts"], 3);
    // A different second result for a finished job is refused too.
    assert!(matches!(
        store
            .complete(long.id, &long.lease_token, &ok("again"), 3100)
            .await,
        Err(StoreError::LeaseLost { .. })
    ));
    // The same result under the same lease again (its answer was lost on the way back):
    // accepted, stored once, not counted stale.
    store
        .complete(long.id, &long.lease_token, &ok("long"), 3200)
        .await
        .unwrap();
    let page = store.results_page(1, JobKind::Noop, 0, 10).await.unwrap();
    assert_eq!(page.len(), 2);
    let counters: std::collections::BTreeMap<_, _> =
        store.counters().await.unwrap().into_iter().collect();
    assert_eq!(counters["stale_results"], 2, "\"late\" and \"again\" only");
    // The late worker's lease never completed anything: its retry stays refused.
    assert!(matches!(
        store
            .complete(lost.id, &lost.lease_token, &ok("rescuer"), 3300)
            .await,
        Err(StoreError::LeaseLost { .. })
    ));
}

async fn failures_back_off_then_die_with_their_history(store: SqlStore) {
    let d = store.create_dataset(&noops("n", 2), 0).await.unwrap().id;
    let k = [JobKind::Noop];
    let mut now = 0;
    let first = store
        .claim(&claim("w", &k, 1, now))
        .await
        .unwrap()
        .remove(0);
    // Transient failures back off 1 s, 2 s, then the third attempt is the last.
    let mut job = first.clone();
    for (attempt, delay) in [(1, 1000), (2, 2000)] {
        let out = store
            .fail(
                job.id,
                &job.lease_token,
                &transient("model_timeout"),
                &POLICY,
                now,
            )
            .await
            .unwrap();
        assert_eq!(
            out,
            FailOutcome::Retrying {
                run_at_ms: now + delay
            },
            "attempt {attempt}"
        );
        let early = store
            .claim(&claim("w", &k, 2, now + delay - 1))
            .await
            .unwrap();
        assert!(
            early.iter().all(|j| j.id != job.id),
            "claimable before its backoff"
        );
        for e in early {
            store
                .complete(e.id, &e.lease_token, &ok("ok"), now)
                .await
                .unwrap();
        }
        now += delay;
        job = store
            .claim(&claim("w", &k, 1, now))
            .await
            .unwrap()
            .remove(0);
        assert_eq!((job.id, job.attempt), (first.id, attempt + 1));
    }
    let out = store
        .fail(
            job.id,
            &job.lease_token,
            &transient("model_timeout"),
            &POLICY,
            now,
        )
        .await
        .unwrap();
    assert_eq!(out, FailOutcome::Dead);
    let failures = store.failures(d, 10).await.unwrap();
    assert_eq!(failures.len(), 1);
    assert_eq!(failures[0].code, "model_timeout");
    assert_eq!(failures[0].image_id, 0);
    let history: Vec<_> = failures[0]
        .attempts
        .iter()
        .map(|a| {
            (
                a.attempt,
                a.outcome.clone().unwrap(),
                a.error_code.clone().unwrap(),
            )
        })
        .collect();
    assert_eq!(history.len(), 3);
    assert!(history
        .iter()
        .all(|(_, o, c)| o == "failed" && c == "model_timeout"));
    assert_eq!(
        store.dataset_counts(d, 0, 10).await.unwrap().failed,
        vec![("model_timeout".to_string(), 1)]
    );
    // Retry-failed gives it another round.
    assert_eq!(store.retry_failed(d, None, 3, now).await.unwrap(), 1);
    let again = store
        .claim(&claim("w", &k, 1, now))
        .await
        .unwrap()
        .remove(0);
    assert_eq!((again.id, again.attempt), (first.id, 4));
    let permanent = ErrorDetail {
        code: "corrupt_image".into(),
        message: "bad bytes".into(),
        transient: false,
    };
    assert_eq!(
        store
            .fail(again.id, &again.lease_token, &permanent, &POLICY, now)
            .await
            .unwrap(),
        FailOutcome::Dead,
        "a permanent error is not retried"
    );
}

async fn a_dead_scene_ends_its_objects_and_retry_brings_them_back(store: SqlStore) {
    let d = store
        .create_dataset(&dataset("d", 1, 3), 0)
        .await
        .unwrap()
        .id;
    let all = [JobKind::Scene, JobKind::Object];
    let scene = store
        .claim(&claim("w", &all, 5, 0))
        .await
        .unwrap()
        .remove(0);
    let permanent = ErrorDetail {
        code: "artifact_missing".into(),
        message: "cam_params.json: not found".into(),
        transient: false,
    };
    store
        .fail(scene.id, &scene.lease_token, &permanent, &POLICY, 1)
        .await
        .unwrap();
    let failed = store.dataset_counts(d, 0, 10).await.unwrap().failed;
    assert_eq!(
        failed,
        vec![
            ("artifact_missing".to_string(), 1),
            ("scene_failed".to_string(), 3)
        ]
    );
    assert_eq!(store.retry_failed(d, None, 3, 2).await.unwrap(), 4);
    assert_eq!(count(&store, d, JobKind::Object, "blocked").await, 3);
    let scene = store
        .claim(&claim("w", &all, 5, 3))
        .await
        .unwrap()
        .remove(0);
    assert_eq!(scene.kind, JobKind::Scene);
    store
        .complete(scene.id, &scene.lease_token, &ok("ok"), 4)
        .await
        .unwrap();
    assert_eq!(store.claim(&claim("w", &all, 5, 5)).await.unwrap().len(), 3);
}

async fn retrying_one_reason_brings_back_what_it_depends_on(store: SqlStore) {
    // Two images; each scene dies, ending its three objects with `scene_failed`.
    let d = store
        .create_dataset(&dataset("d", 2, 3), 0)
        .await
        .unwrap()
        .id;
    let all = [JobKind::Scene, JobKind::Object];
    let codes = ["artifact_missing", "model_timeout"];
    for (scene, code) in store
        .claim(&claim("w", &all, 5, 0))
        .await
        .unwrap()
        .iter()
        .zip(codes)
    {
        let f = ErrorDetail {
            code: code.into(),
            message: "m".into(),
            transient: false,
        };
        store
            .fail(scene.id, &scene.lease_token, &f, &POLICY, 1)
            .await
            .unwrap();
    }
    // Retrying the first scene's reason brings its objects back, waiting for it.
    assert_eq!(
        store
            .retry_failed(d, Some("artifact_missing"), 3, 2)
            .await
            .unwrap(),
        4
    );
    assert_eq!(count(&store, d, JobKind::Object, "blocked").await, 3);
    assert_eq!(count(&store, d, JobKind::Scene, "failed").await, 1);
    // Retrying `scene_failed` brings the second image's dead scene back with its objects.
    assert_eq!(
        store
            .retry_failed(d, Some("scene_failed"), 3, 3)
            .await
            .unwrap(),
        4
    );
    assert_eq!(count(&store, d, JobKind::Object, "blocked").await, 6);
    assert_eq!(count(&store, d, JobKind::Scene, "available").await, 2);
    assert_eq!(
        store.retry_failed(d, Some("nothing"), 3, 4).await.unwrap(),
        0
    );
}

async fn scores_minutes_and_images_are_queryable(store: SqlStore) {
    let d = store
        .create_dataset(&dataset("d", 2, 2), 0)
        .await
        .unwrap()
        .id;
    let all = [JobKind::Scene, JobKind::Object];
    for s in store.claim(&claim("w", &all, 5, 0)).await.unwrap() {
        store
            .complete(s.id, &s.lease_token, &ok("ok"), 59_000)
            .await
            .unwrap();
    }
    for (i, o) in store
        .claim(&claim("w", &all, 5, 60_000))
        .await
        .unwrap()
        .iter()
        .enumerate()
    {
        let success = JobSuccess {
            score: Some([0.9, 0.2, 0.5, 0.7][i]),
            ..ok("box")
        };
        store
            .complete(
                o.id,
                &o.lease_token,
                &success,
                60_000 + 70_000 * (i as i64 % 2),
            )
            .await
            .unwrap();
    }
    let worst = store.lowest_scores(d, 2).await.unwrap();
    assert_eq!(
        worst.iter().map(|r| r.score).collect::<Vec<_>>(),
        vec![Some(0.2), Some(0.5)]
    );
    assert!(worst
        .iter()
        .all(|r| r.kind == JobKind::Object && r.outcome == "box"));
    assert_eq!(
        store.finished_per_minute(d, 0).await.unwrap(),
        vec![(0, 2), (60_000, 2), (120_000, 2)]
    );
    assert_eq!(
        store.finished_per_minute(d, 100_000).await.unwrap(),
        vec![(120_000, 2)]
    );
    let image = store.image_results(d, 1000).await.unwrap();
    let kinds: Vec<JobKind> = image.iter().map(|r| r.kind).collect();
    assert_eq!(
        kinds,
        vec![JobKind::Scene, JobKind::Object, JobKind::Object]
    );
}

async fn cancel_stops_queued_jobs_and_tells_running_workers(store: SqlStore) {
    let d = store.create_dataset(&noops("n", 5), 0).await.unwrap().id;
    let k = [JobKind::Noop];
    let running = store.claim(&claim("w", &k, 1, 0)).await.unwrap().remove(0);
    assert_eq!(store.cancel(d).await.unwrap(), 5);
    assert!(store.claim(&claim("w", &k, 5, 1)).await.unwrap().is_empty());
    assert_eq!(
        store
            .heartbeat(running.id, &running.lease_token, 1000, 2)
            .await
            .unwrap(),
        HeartbeatReply::Cancelled
    );
    assert!(matches!(
        store
            .complete(running.id, &running.lease_token, &ok("x"), 3)
            .await,
        Err(StoreError::LeaseLost { .. })
    ));
    assert!(store.dataset(d).await.unwrap().cancelled);
    assert!(matches!(
        store.cancel(d + 7).await,
        Err(StoreError::NotFound { .. })
    ));
}

/// An object job that finds its scene's output gone sends the scene back to the queue and
/// waits for it with the image's other objects, instead of dying (with the scene cache
/// deleted mid-run, 440 of 865 objects used to die and retry-failed ran them into the same
/// error); on the scene's new result every object runs, none is dead.
async fn a_missing_scene_output_runs_the_scene_again(store: SqlStore) {
    let d = store
        .create_dataset(&dataset("d", 1, 3), 0)
        .await
        .unwrap()
        .id;
    let all = [JobKind::Scene, JobKind::Object];
    let success = |result: serde_json::Value| JobSuccess {
        outcome: "ok".into(),
        result,
        stage_ms: Default::default(),
        score: None,
    };
    let scene = store
        .claim(&claim("w", &all, 1, 1))
        .await
        .unwrap()
        .remove(0);
    store
        .complete(scene.id, &scene.lease_token, &success(json!({"run": 1})), 2)
        .await
        .unwrap();
    let objects = store.claim(&claim("w", &all, 2, 3)).await.unwrap();
    assert_eq!(objects.len(), 2);
    let missing = ErrorDetail {
        code: la3d_store::SCENE_OUTPUT_MISSING.into(),
        message: "scene_depth.npy: missing".into(),
        transient: true,
    };
    store
        .fail(objects[0].id, &objects[0].lease_token, &missing, &POLICY, 4)
        .await
        .unwrap();
    assert_eq!(count(&store, d, JobKind::Scene, "available").await, 1);
    // The third object (not yet claimed) and the failing one wait; the running one's
    // failure joins them.
    assert_eq!(count(&store, d, JobKind::Object, "blocked").await, 2);
    store
        .fail(objects[1].id, &objects[1].lease_token, &missing, &POLICY, 5)
        .await
        .unwrap();
    assert_eq!(count(&store, d, JobKind::Object, "blocked").await, 3);
    assert_eq!(count(&store, d, JobKind::Object, "failed").await, 0);
    let again = store.claim(&claim("w", &all, 5, 6)).await.unwrap();
    assert_eq!(again.len(), 1);
    assert_eq!((again[0].id, again[0].kind), (scene.id, JobKind::Scene));
    store
        .complete(
            again[0].id,
            &again[0].lease_token,
            &success(json!({"run": 2})),
            7,
        )
        .await
        .unwrap();
    let objects = store.claim(&claim("w", &all, 5, 8)).await.unwrap();
    assert_eq!(objects.len(), 3);
    for o in &objects {
        assert_eq!(o.scene, Some(json!({"run": 2})));
        store
            .complete(o.id, &o.lease_token, &success(json!({})), 9)
            .await
            .unwrap();
    }
    assert_eq!(count(&store, d, JobKind::Object, "succeeded").await, 3);
}

/// A cancelled dataset stays stopped: retrying its dead jobs is refused (it used to revive
/// them, and claims handed them out), claims skip its jobs whatever their state; resumed on
/// purpose, its cancelled jobs run again and its dead ones can be retried.
async fn a_cancelled_dataset_stays_stopped_until_resumed(store: SqlStore) {
    let d = store.create_dataset(&noops("n", 3), 0).await.unwrap().id;
    let k = [JobKind::Noop];
    let dying = store.claim(&claim("w", &k, 1, 0)).await.unwrap().remove(0);
    let failure = ErrorDetail {
        transient: false,
        ..transient("broken")
    };
    store
        .fail(dying.id, &dying.lease_token, &failure, &POLICY, 1)
        .await
        .unwrap();
    assert_eq!(store.cancel(d).await.unwrap(), 2);
    assert!(matches!(
        store.retry_failed(d, None, 3, 2).await,
        Err(StoreError::Cancelled { .. })
    ));
    assert!(store.claim(&claim("w", &k, 5, 3)).await.unwrap().is_empty());
    // Another dataset's jobs are still handed out.
    let other = store.create_dataset(&noops("m", 1), 3).await.unwrap().id;
    let claimed = store.claim(&claim("w", &k, 5, 4)).await.unwrap();
    assert_eq!(
        claimed.iter().map(|j| j.dataset_id).collect::<Vec<_>>(),
        vec![other]
    );
    assert_eq!(store.resume(d, 5).await.unwrap(), 2);
    assert!(!store.dataset(d).await.unwrap().cancelled);
    let resumed = store.claim(&claim("w", &k, 5, 6)).await.unwrap();
    assert_eq!(resumed.len(), 2);
    assert!(resumed.iter().all(|j| j.dataset_id == d));
    assert_eq!(store.retry_failed(d, None, 3, 7).await.unwrap(), 1);
    assert!(matches!(
        store.resume(d + 99, 8).await,
        Err(StoreError::NotFound { .. })
    ));
}

async fn results_page_in_id_order(store: SqlStore) {
    let d = store.create_dataset(&noops("n", 25), 0).await.unwrap().id;
    let k = [JobKind::Noop];
    for j in store.claim(&claim("w", &k, 25, 0)).await.unwrap() {
        store
            .complete(j.id, &j.lease_token, &ok("ok"), 1)
            .await
            .unwrap();
    }
    let mut after = 0;
    let mut seen = Vec::new();
    loop {
        let page = store
            .results_page(d, JobKind::Noop, after, 10)
            .await
            .unwrap();
        let Some(last) = page.last() else { break };
        after = last.job_id;
        seen.extend(page.iter().map(|r| r.job_id));
    }
    assert_eq!(seen.len(), 25);
    assert!(seen.windows(2).all(|w| w[0] < w[1]));
    let workers = store.workers().await.unwrap();
    assert_eq!(workers.len(), 1);
    assert_eq!(workers[0].id, "w");
    let counts = store.job_counts().await.unwrap();
    assert_eq!(
        counts,
        vec![(JobKind::Noop, la3d_store::JobState::Succeeded, 25)]
    );
    store.ping().await.unwrap();
}

async fn an_embedded_restart_releases_every_lease_at_once(store: SqlStore) {
    store.create_dataset(&noops("n", 4), 0).await.unwrap();
    let k = [JobKind::Noop];
    let held = store.claim(&claim("crashed", &k, 3, 0)).await.unwrap();
    assert_eq!(
        store.running_by_worker().await.unwrap(),
        vec![("crashed".to_string(), 3)]
    );
    assert_eq!(store.release_all_running(10).await.unwrap(), 3);
    assert!(store.running_by_worker().await.unwrap().is_empty());
    let again = store.claim(&claim("next", &k, 4, 10)).await.unwrap();
    assert_eq!(again.len(), 4, "released at once, no backoff");
    assert!(matches!(
        store
            .complete(held[0].id, &held[0].lease_token, &ok("old"), 11)
            .await,
        Err(StoreError::LeaseLost { .. })
    ));
}

async fn migrations_apply_once(backend: Backend) {
    let Some(url) = fresh_url(backend).await else {
        return;
    };
    let a = SqlStore::connect(&url).await.unwrap();
    a.create_dataset(&noops("n", 3), 0).await.unwrap();
    drop(a);
    let b = SqlStore::connect(&url).await.unwrap();
    assert_eq!(
        b.datasets().await.unwrap().len(),
        1,
        "reconnecting keeps the data"
    );
}

/// A snapshot's pages all show the store as it was when it was opened: a scene and its
/// object finishing after it are in none of its pages (the export's `images` and
/// `annotations` agree), while a fresh read sees them.
async fn a_snapshot_reads_every_page_as_of_one_moment(store: SqlStore) {
    let id = store
        .create_dataset(&dataset("snap", 3, 1), 0)
        .await
        .unwrap()
        .id;
    let scenes = [JobKind::Scene];
    let objects = [JobKind::Object];
    // The first image is done before the snapshot; the second after it.
    let first = store.claim(&claim("w", &scenes, 1, 1)).await.unwrap();
    store
        .complete(first[0].id, &first[0].lease_token, &ok("ok"), 2)
        .await
        .unwrap();
    let mut snapshot = store.snapshot().await.unwrap();
    let before = snapshot
        .results_page(id, JobKind::Scene, 0, 100)
        .await
        .unwrap();
    assert_eq!(before.len(), 1);
    let second = store.claim(&claim("w", &scenes, 1, 3)).await.unwrap();
    store
        .complete(second[0].id, &second[0].lease_token, &ok("ok"), 4)
        .await
        .unwrap();
    let object = store.claim(&claim("w", &objects, 2, 5)).await.unwrap();
    assert_eq!(
        object.len(),
        2,
        "both finished scenes' objects are runnable"
    );
    for o in &object {
        store
            .complete(o.id, &o.lease_token, &ok("box"), 6)
            .await
            .unwrap();
    }
    // The snapshot: one scene, none of the objects; a page after the first one too.
    let scenes_now = snapshot
        .results_page(id, JobKind::Scene, 0, 100)
        .await
        .unwrap();
    assert_eq!(
        scenes_now.iter().map(|r| r.job_id).collect::<Vec<_>>(),
        vec![first[0].id]
    );
    assert!(snapshot
        .results_page(id, JobKind::Scene, first[0].id, 100)
        .await
        .unwrap()
        .is_empty());
    assert!(snapshot
        .results_page(id, JobKind::Object, 0, 100)
        .await
        .unwrap()
        .is_empty());
    drop(snapshot);
    // Outside it, the store as it is.
    assert_eq!(
        store
            .results_page(id, JobKind::Scene, 0, 100)
            .await
            .unwrap()
            .len(),
        2
    );
    assert_eq!(
        store
            .results_page(id, JobKind::Object, 0, 100)
            .await
            .unwrap()
            .len(),
        2
    );
}

/// An image with two boxes and a boxless annotation, entered into the review.
async fn reviewed_dataset(store: &SqlStore) -> i64 {
    let id = store
        .create_dataset(&dataset("review", 2, 1), 0)
        .await
        .unwrap()
        .id;
    let boxed = |score: f64| {
        json!({"center_cam": [0.0, 0.0, 5.0], "dimensions": [1.0, 1.0, 1.0],
        "R_cam": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "score": score, "category_name": "chair"})
    };
    let images = vec![
        NewReviewImage {
            image_id: 1000,
            min_score: Some(0.7),
            category: Some("chair".into()),
            boxes: vec![NewReviewBox {
                annotation_id: 1,
                pseudo: Some(boxed(0.7)),
                score: Some(0.7),
                category_name: "chair".into(),
            }],
        },
        NewReviewImage {
            image_id: 1001,
            min_score: Some(0.2),
            category: Some("chair".into()),
            boxes: vec![
                NewReviewBox {
                    annotation_id: 2,
                    pseudo: Some(boxed(0.2)),
                    score: Some(0.2),
                    category_name: "chair".into(),
                },
                NewReviewBox {
                    annotation_id: 3,
                    pseudo: None,
                    score: None,
                    category_name: "".into(),
                },
            ],
        },
    ];
    assert_eq!(store.open_review(id, &images).await.unwrap(), 2);
    // Opening again adds nothing and changes nothing.
    assert_eq!(store.open_review(id, &images).await.unwrap(), 0);
    id
}

fn edited(status: &str, x: f64) -> BoxState {
    BoxState {
        status: status.into(),
        current: Some(
            json!({"center_cam": [x, 0.0, 5.0], "dimensions": [1.0, 1.0, 1.0],
            "R_cam": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]}),
        ),
        reason: None,
        annotator: Some("ann".into()),
        edits: 1,
        unsure: false,
    }
}

/// A claim naming an image takes that one, out of the order, only while nobody holds it;
/// an image not in the review is never handed out.
async fn a_named_image_is_claimed_only_when_free(store: SqlStore) {
    let id = reviewed_dataset(&store).await;
    let ann = store
        .claim_review(id, "ann", ClaimOrder::Only(1000), 1000, 10)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(
        ann.image_id, 1000,
        "the named image, not the lowest score's"
    );
    assert!(store
        .claim_review(id, "bob", ClaimOrder::Only(1000), 1000, 10)
        .await
        .unwrap()
        .is_none());
    assert!(store
        .claim_review(id, "bob", ClaimOrder::Only(4242), 1000, 10)
        .await
        .unwrap()
        .is_none());
    let bob = store
        .claim_review(id, "bob", ClaimOrder::Only(1001), 1000, 10)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(bob.image_id, 1001);
    // Ann's lease lapses: the image is free to be named again.
    let carl = store
        .claim_review(id, "carl", ClaimOrder::Only(1000), 1000, 2000)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(
        (carl.image_id, carl.holder.as_deref()),
        (1000, Some("carl"))
    );
}

/// Images are leased one annotator at a time, lowest score first; a lapsed lease frees the
/// image; each change needs the live lease and the current version (else 409, nothing
/// changes); undo and redo walk the history; submit ends the lease.
async fn review_leases_versions_undo_and_redo(store: SqlStore) {
    let id = reviewed_dataset(&store).await;
    let first = store
        .claim_review(id, "ann", ClaimOrder::Score, 1000, 10)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(first.image_id, 1001, "lowest score first");
    let second = store
        .claim_review(id, "bob", ClaimOrder::Score, 1000, 10)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(second.image_id, 1000, "never the image another holds");
    assert!(store
        .claim_review(id, "carl", ClaimOrder::Score, 1000, 10)
        .await
        .unwrap()
        .is_none());
    let token = first.lease_token.clone().unwrap();
    let write = |version: i64, now_ms: i64| ReviewWrite {
        dataset: id,
        image: 1001,
        token: &token,
        version,
        now_ms,
    };
    let target = |x: f64| ReviewTarget::Box {
        annotation_id: 2,
        after: edited("refined", x),
    };
    let v1 = store
        .change_review(&write(0, 20), &target(0.5))
        .await
        .unwrap();
    assert_eq!(v1, 1);
    // A stale page: refused, nothing changed.
    let stale = store.change_review(&write(0, 21), &target(9.0)).await;
    assert!(
        matches!(stale, Err(StoreError::StaleVersion { current: 1, .. })),
        "{stale:?}"
    );
    // A wrong token: refused.
    let wrong = ReviewWrite {
        token: "nope",
        ..write(1, 21)
    };
    assert!(matches!(
        store.change_review(&wrong, &target(9.0)).await,
        Err(StoreError::ReviewLeaseLost { .. })
    ));
    let v2 = store
        .change_review(&write(1, 22), &target(0.7))
        .await
        .unwrap();
    let v3 = store
        .change_review(
            &write(v2, 23),
            &ReviewTarget::Image {
                discarded: Some("wrong_geometry".into()),
            },
        )
        .await
        .unwrap();
    let r = store.review_image(id, 1001).await.unwrap();
    assert_eq!(
        (r.image.version, r.image.discarded.as_deref()),
        (3, Some("wrong_geometry"))
    );
    assert!(r.can_undo && !r.can_redo);
    let x = |r: &la3d_store::review::ReviewImage| {
        r.boxes[0].state.current.as_ref().unwrap()["center_cam"][0]
            .as_f64()
            .unwrap()
    };
    assert_eq!(x(&r), 0.7);
    // Undo twice: the discard, then the second edit.
    let v4 = store.undo_review(&write(v3, 24), false).await.unwrap();
    let v5 = store.undo_review(&write(v4, 25), false).await.unwrap();
    let r = store.review_image(id, 1001).await.unwrap();
    assert_eq!((r.image.discarded.as_deref(), x(&r)), (None, 0.5));
    assert!(r.can_undo && r.can_redo);
    // Redo brings back the second edit.
    let v6 = store.undo_review(&write(v5, 26), true).await.unwrap();
    let r = store.review_image(id, 1001).await.unwrap();
    assert_eq!(x(&r), 0.7);
    // A new change clears what is left to redo (the discard).
    let v7 = store
        .change_review(&write(v6, 27), &target(0.9))
        .await
        .unwrap();
    let r = store.review_image(id, 1001).await.unwrap();
    assert!(!r.can_redo);
    assert_eq!(
        store.undo_review(&write(v7, 28), true).await.unwrap(),
        v7,
        "nothing to redo"
    );
    // Every change is an event, with what was before and after.
    let events = store.review_events(id).await.unwrap();
    let actions: Vec<&str> = events.iter().map(|e| e.action.as_str()).collect();
    assert_eq!(
        actions,
        ["refined", "refined", "discard", "undo", "undo", "redo", "refined"]
    );
    assert_eq!(
        events[1].before.as_ref().unwrap()["box"]["center_cam"][0],
        0.5
    );
    assert_eq!(
        events[1].after.as_ref().unwrap()["box"]["center_cam"][0],
        0.7
    );
    // The lease runs out: another annotator gets the image, the first is refused.
    let taken = store
        .claim_review(id, "carl", ClaimOrder::Score, 1000, 2000)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(taken.image_id, 1001);
    assert!(matches!(
        store.change_review(&write(v7, 2001), &target(1.0)).await,
        Err(StoreError::ReviewLeaseLost { .. })
    ));
    let carl = taken.lease_token.unwrap();
    let carl_write = ReviewWrite {
        dataset: id,
        image: 1001,
        token: &carl,
        version: v7,
        now_ms: 2001,
    };
    assert_eq!(
        store
            .renew_review(id, 1001, &carl, 1000, 2500)
            .await
            .unwrap(),
        3500
    );
    store.submit_review(&carl_write, 40_000).await.unwrap();
    let (images, boxes) = store.review_rows(id).await.unwrap();
    let done = images.iter().find(|i| i.image_id == 1001).unwrap();
    assert_eq!(
        (
            done.state.as_str(),
            done.time_ms,
            done.lease_token.as_deref()
        ),
        ("done", 40_000, None)
    );
    assert_eq!(boxes.len(), 3);
    // Bob's lease lapsed too: his image comes back; the submitted one never does.
    let next = store
        .claim_review(id, "carl", ClaimOrder::Score, 1000, 2600)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(next.image_id, 1000);
    assert!(store
        .claim_review(id, "dan", ClaimOrder::Score, 1000, 2700)
        .await
        .unwrap()
        .is_none());
}

/// A box change is made from the box as the changing transaction reads it, with the
/// lease's holder as the annotator: a change at v+1 sent with one at v keeps the first
/// (before, the caller built it from its own earlier read and reverted the first). A
/// refusal of the builder changes nothing.
async fn a_box_change_is_built_from_the_row_it_checks(store: SqlStore) {
    let id = reviewed_dataset(&store).await;
    let held = store
        .claim_review(id, "ann", ClaimOrder::Only(1001), 60_000, 10)
        .await
        .unwrap()
        .unwrap();
    let token = held.lease_token.unwrap();
    let write = |version: i64| ReviewWrite {
        dataset: id,
        image: 1001,
        token: &token,
        version,
        now_ms: 20,
    };
    let edit = |row: &ReviewBoxRow, holder: &str| {
        let mut after = edited("refined", 0.5);
        after.annotator = Some(holder.to_string());
        after.edits = row.state.edits + 1;
        Ok(after)
    };
    let v1 = store.change_box(&write(0), 2, &edit).await.unwrap();
    let seen = std::sync::Mutex::new(None);
    let reject = |row: &ReviewBoxRow, _: &str| {
        *seen.lock().unwrap() = Some(row.state.clone());
        Ok(BoxState {
            status: "rejected".into(),
            ..row.state.clone()
        })
    };
    let v2 = store.change_box(&write(v1), 2, &reject).await.unwrap();
    assert_eq!(v2, v1 + 1);
    let r = store.review_image(id, 1001).await.unwrap();
    let b = &r.boxes[0];
    assert_eq!(b.state.status, "rejected");
    assert_eq!(
        b.state.current,
        edited("refined", 0.5).current,
        "the edit stays"
    );
    assert_eq!(b.state.annotator.as_deref(), Some("ann"));
    assert_eq!(seen.lock().unwrap().as_ref().unwrap().status, "refined");
    // Refused: the version and the box stay, and no event is written.
    let events = store.review_events(id).await.unwrap().len();
    let refuse = |_: &ReviewBoxRow, _: &str| {
        Err(ChangeRefused {
            code: "no_box",
            message: "nothing to accept".into(),
        })
    };
    let refused = store.change_box(&write(v2), 2, &refuse).await;
    assert!(
        matches!(&refused, Err(StoreError::ChangeRefused(r)) if r.code == "no_box"),
        "{refused:?}"
    );
    let after = store.review_image(id, 1001).await.unwrap();
    assert_eq!(after.image.version, v2);
    assert_eq!(after.boxes, r.boxes);
    assert_eq!(store.review_events(id).await.unwrap().len(), events);
    // A box of another image, or none: not found, nothing changes.
    assert!(matches!(
        store.change_box(&write(v2), 1, &edit).await,
        Err(StoreError::NotFound { .. })
    ));
    // A flag of unsure is kept with the box, and undone like any change.
    let flag = |row: &ReviewBoxRow, _: &str| {
        Ok(BoxState {
            unsure: true,
            ..row.state.clone()
        })
    };
    let flagged = store.change_box(&write(v2), 2, &flag).await.unwrap();
    assert!(
        store.review_image(id, 1001).await.unwrap().boxes[0]
            .state
            .unsure
    );
    let v2 = store.undo_review(&write(flagged), false).await.unwrap();
    assert!(
        !store.review_image(id, 1001).await.unwrap().boxes[0]
            .state
            .unsure
    );
    // A discarded image's boxes do not change until it is taken back.
    let v3 = store
        .change_review(
            &write(v2),
            &ReviewTarget::Image {
                discarded: Some("wrong_geometry".into()),
            },
        )
        .await
        .unwrap();
    let on_discarded = store.change_box(&write(v3), 2, &edit).await;
    assert!(
        matches!(&on_discarded, Err(StoreError::ChangeRefused(r)) if r.code == "discarded"),
        "{on_discarded:?}"
    );
    assert_eq!(store.review_image(id, 1001).await.unwrap().boxes, r.boxes);
    let v4 = store
        .change_review(&write(v3), &ReviewTarget::Image { discarded: None })
        .await
        .unwrap();
    store.change_box(&write(v4), 2, &edit).await.unwrap();
    let events = store.review_events(id).await.unwrap();
    assert!(events.iter().all(|e| e.annotator == "ann"), "{events:?}");
}

/// A submitted image is reopened only on purpose (`Reopen`), by one annotator at a time:
/// an ordinary claim, or a claim of that image, never hands it out again; reopened it takes
/// changes and is done again when submitted again, its time added up.
async fn a_submitted_image_is_reopened_on_purpose_by_one(store: SqlStore) {
    let id = reviewed_dataset(&store).await;
    let store = &store;
    let claim = |who: &'static str, order: ClaimOrder, now: i64| async move {
        store
            .claim_review(id, who, order, 60_000, now)
            .await
            .unwrap()
    };
    let held = claim("ann", ClaimOrder::Only(1001), 10).await.unwrap();
    let token = held.lease_token.unwrap();
    fn write(dataset: i64, token: &str, version: i64, now_ms: i64) -> ReviewWrite<'_> {
        ReviewWrite {
            dataset,
            image: 1001,
            token,
            version,
            now_ms,
        }
    }
    store
        .submit_review(&write(id, &token, 0, 20), 500)
        .await
        .unwrap();
    assert!(claim("bob", ClaimOrder::Only(1001), 30).await.is_none());
    assert!(
        claim("bob", ClaimOrder::Image, 30)
            .await
            .map(|r| r.image_id)
            != Some(1001)
    );
    // Image 1000, which bob's claim just took: held, so nobody reopens it.
    assert!(claim("bob", ClaimOrder::Reopen(1000), 40).await.is_none());
    let again = claim("ann", ClaimOrder::Reopen(1001), 50).await.unwrap();
    assert_eq!((again.state.as_str(), again.version), ("held", 1));
    assert!(claim("carl", ClaimOrder::Reopen(1001), 60).await.is_none());
    let token = again.lease_token.unwrap();
    let accept = |row: &ReviewBoxRow, holder: &str| {
        Ok(BoxState {
            status: "accepted".into(),
            annotator: Some(holder.to_string()),
            ..row.state.clone()
        })
    };
    let v = store
        .change_box(&write(id, &token, 1, 70), 2, &accept)
        .await
        .unwrap();
    store
        .submit_review(&write(id, &token, v, 80), 300)
        .await
        .unwrap();
    let done = store.review_image(id, 1001).await.unwrap();
    assert_eq!(
        (done.image.state.as_str(), done.image.time_ms),
        ("done", 800)
    );
    assert_eq!(done.boxes[0].state.status, "accepted");
}

/// Two changes of one image at one version, at once: exactly one is applied and the other
/// is refused as stale, every time (PostgreSQL's default isolation let both pass the
/// version check before; the image's row is now locked by it).
async fn concurrent_changes_at_one_version_apply_once(store: SqlStore) {
    let id = reviewed_dataset(&store).await;
    let held = store
        .claim_review(id, "ann", ClaimOrder::Only(1001), 600_000, 10)
        .await
        .unwrap()
        .unwrap();
    let token = held.lease_token.unwrap();
    let store = Arc::new(store);
    let mut version = 0;
    for trial in 0..20 {
        let change = |x: f64| {
            let store = store.clone();
            let token = token.clone();
            tokio::spawn(async move {
                let write = ReviewWrite {
                    dataset: id,
                    image: 1001,
                    token: &token,
                    version,
                    now_ms: 20,
                };
                let target = ReviewTarget::Box {
                    annotation_id: 2,
                    after: edited("refined", x),
                };
                store.change_review(&write, &target).await
            })
        };
        let (a, b) = (change(1.0 + trial as f64), change(-1.0 - trial as f64));
        let (a, b) = (a.await.unwrap(), b.await.unwrap());
        let applied: Vec<i64> = [&a, &b]
            .iter()
            .filter_map(|r| r.as_ref().ok().copied())
            .collect();
        assert_eq!(applied.len(), 1, "trial {trial}: {a:?} {b:?}");
        assert!(
            [&a, &b]
                .iter()
                .any(|r| matches!(r, Err(StoreError::StaleVersion { .. }))),
            "trial {trial}: {a:?} {b:?}"
        );
        version = applied[0];
        let events = store.review_events(id).await.unwrap();
        assert_eq!(events.len() as i64, version, "one event per applied change");
    }
}

/// Completions and heartbeats that arrived together are written in one transaction, each
/// under its own lease: heartbeats extended or refused one by one; completions stored with
/// their stage times, a late one refused and counted, one sent twice (its answer lost)
/// stored once. One the database cannot hold (PostgreSQL has no NUL in text) fails alone:
/// the rest of its batch is written.
async fn a_batch_answers_each_request_on_its_own_lease(store: SqlStore) {
    store.create_dataset(&noops("batch", 4), 0).await.unwrap();
    let k = [JobKind::Noop];
    let jobs = store.claim(&claim("w", &k, 4, 0)).await.unwrap();
    assert_eq!(jobs.len(), 4);
    let beats = [
        Beat {
            job: jobs[0].id,
            token: &jobs[0].lease_token,
        },
        Beat {
            job: jobs[1].id,
            token: "not-its-token",
        },
        Beat {
            job: jobs[2].id,
            token: &jobs[2].lease_token,
        },
    ];
    let replies = store.heartbeat_batch(&beats, 1000, 100).await;
    let extended = HeartbeatReply::Extended {
        lease_expires_ms: 1100,
    };
    assert!(
        matches!(&replies[0], Ok(r) if *r == extended),
        "{replies:?}"
    );
    assert!(matches!(replies[1], Err(StoreError::LeaseLost { .. })));
    assert!(
        matches!(&replies[2], Ok(r) if *r == extended),
        "{replies:?}"
    );
    assert_eq!(replies.len(), 3);

    let mut timed = ok("first");
    timed.stage_ms.insert("pose".into(), 2.5);
    let (late, nul, fourth) = (ok("late"), ok("no\0nul"), ok("fourth"));
    let batch = [
        Completion {
            job: jobs[0].id,
            token: &jobs[0].lease_token,
            success: &timed,
        },
        Completion {
            job: jobs[1].id,
            token: "not-its-token",
            success: &late,
        },
        Completion {
            job: jobs[0].id,
            token: &jobs[0].lease_token,
            success: &timed,
        },
        Completion {
            job: jobs[2].id,
            token: &jobs[2].lease_token,
            success: &nul,
        },
        Completion {
            job: jobs[3].id,
            token: &jobs[3].lease_token,
            success: &fourth,
        },
    ];
    let results = store.complete_batch(&batch, 200).await;
    assert_eq!(results.len(), 5);
    assert!(results[0].is_ok(), "{results:?}");
    assert!(matches!(results[1], Err(StoreError::LeaseLost { .. })));
    assert!(results[2].is_ok(), "the same result again: {results:?}");
    match store.backend() {
        Backend::Postgres => assert!(
            matches!(results[3], Err(StoreError::Database(_))),
            "{results:?}"
        ),
        Backend::Sqlite => assert!(results[3].is_ok(), "{results:?}"),
    }
    assert!(results[4].is_ok(), "{results:?}");
    let page = store.results_page(1, JobKind::Noop, 0, 10).await.unwrap();
    let stored: Vec<_> = page
        .iter()
        .map(|r| (r.job_id, r.outcome.as_str()))
        .filter(|(_, o)| !o.contains('\0'))
        .collect();
    assert_eq!(stored, vec![(jobs[0].id, "first"), (jobs[3].id, "fourth")]);
    // `ok` times one stage, `object`; the first result a second one. Each result stored
    // once has its stage times once (the NUL one too, where SQLite holds it).
    let mut times = store.recent_stage_ms(10).await.unwrap();
    times.sort_by(|a, b| a.0.cmp(&b.0));
    let stored_results = page.len();
    let mut expected = vec![("object".to_string(), 2.5); stored_results];
    expected.push(("pose".to_string(), 2.5));
    assert_eq!(times, expected);
    let counters: std::collections::BTreeMap<_, _> =
        store.counters().await.unwrap().into_iter().collect();
    assert_eq!(counters["stale_results"], 1);
}

macro_rules! conformance {
    ($($case:ident),* $(,)?) => {
        mod sqlite {
            $(
                #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
                async fn $case() {
                    let store = la3d_store::testing::fresh_store(la3d_store::Backend::Sqlite)
                        .await
                        .expect("SQLite is always available");
                    super::$case(store).await;
                }
            )*
            #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
            async fn migrations_apply_once() {
                super::migrations_apply_once(la3d_store::Backend::Sqlite).await;
            }
        }
        mod postgres {
            $(
                #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
                async fn $case() {
                    if let Some(store) =
                        la3d_store::testing::fresh_store(la3d_store::Backend::Postgres).await
                    {
                        super::$case(store).await;
                    }
                }
            )*
            #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
            async fn migrations_apply_once() {
                super::migrations_apply_once(la3d_store::Backend::Postgres).await;
            }
        }
    };
}

conformance!(
    a_submitted_image_is_reopened_on_purpose_by_one,
    submission_is_idempotent_by_name,
    a_batch_answers_each_request_on_its_own_lease,
    object_jobs_wait_for_their_scene_and_carry_its_result,
    concurrent_claims_never_hand_out_a_job_twice,
    heartbeats_keep_a_long_job_and_a_reaped_lease_refuses_its_late_result,
    failures_back_off_then_die_with_their_history,
    a_dead_scene_ends_its_objects_and_retry_brings_them_back,
    cancel_stops_queued_jobs_and_tells_running_workers,
    a_cancelled_dataset_stays_stopped_until_resumed,
    a_missing_scene_output_runs_the_scene_again,
    results_page_in_id_order,
    an_embedded_restart_releases_every_lease_at_once,
    retrying_one_reason_brings_back_what_it_depends_on,
    scores_minutes_and_images_are_queryable,
    a_snapshot_reads_every_page_as_of_one_moment,
    review_leases_versions_undo_and_redo,
    a_named_image_is_claimed_only_when_free,
    a_box_change_is_built_from_the_row_it_checks,
    concurrent_changes_at_one_version_apply_once,
);

#[test]
fn backoff_is_exponential_capped_and_jittered() {
    let p = RetryPolicy {
        base_ms: 100,
        cap_ms: 5000,
        jitter: 1.1,
    };
    let d: Vec<i64> = (1..=8).map(|a| p.delay_ms(a)).collect();
    assert_eq!(d, vec![110, 220, 440, 880, 1760, 3520, 5500, 5500]);
}
