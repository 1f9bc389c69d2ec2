//! The review over HTTP, on both stores: a labelled synthetic dataset opened for review,
//! two annotators who never hold one image, an edit made with the geometry's own edit and
//! stored exactly, a stale page refused with 409, reject, discard, undo and redo, submit,
//! and the annotator role kept to reading and reviewing.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::time::Duration;

use la3d_api::{
    BoxStatus, CameraBox, Client, ClientError, DatasetState, DiscardReason, ImageReview,
    RejectReason, ReviewChange, ReviewChangeBody, ReviewClaimBody, ReviewOrder, ReviewSubmitBody,
    SubmitDataset,
};
use la3d_coordinator::testing::spawn_app;
use la3d_coordinator::Config;
use la3d_geometry::box_edit::{apply, BoxEdit, LocalAxis};
use la3d_geometry::{Box3D, Matrix3, Point3, Rotation3};
use la3d_store::Backend;
use la3d_worker::WorkerConfig;

const ADMIN: &str = "review-admin";
const WORKER: &str = "review-worker";
const ANNOTATOR: &str = "review-annotator";

fn to_box(b: &CameraBox) -> Box3D {
    let [x, y, z] = b.center_cam;
    Box3D::new(
        Point3::new(x, y, z),
        b.dimensions,
        Rotation3::from_matrix_unchecked(Matrix3::from_fn(|i, j| b.r_cam[i][j])),
    )
    .unwrap()
}

fn from_box(b: &Box3D) -> CameraBox {
    let m = b.cam_from_obj.matrix();
    CameraBox {
        center_cam: [b.center_in_cam.x, b.center_in_cam.y, b.center_in_cam.z],
        dimensions: b.dimensions_whl_m,
        r_cam: [0, 1, 2].map(|i| [m[(i, 0)], m[(i, 1)], m[(i, 2)]]),
    }
}

async fn change(
    client: &Client,
    dataset: i64,
    image: &ImageReview,
    token: &str,
    change: ReviewChange,
) -> Result<ImageReview, ClientError> {
    client
        .change_review(
            dataset,
            image.image_id,
            &ReviewChangeBody {
                token: token.to_string(),
                version: image.version,
                change,
            },
        )
        .await
}

/// A coordinator with a labelled 4-image synthetic dataset (its id and folder), and the
/// admin's client.
async fn labelled(
    backend: Backend,
    config: Config,
) -> Option<(
    la3d_coordinator::testing::TestApp,
    Client,
    i64,
    la3d_testkit::TempDir,
)> {
    let dir = la3d_testkit::temp_dir("review");
    la3d_testkit::synth_into(&dir, 4, 5, la3d_synth::Profile::Realistic);
    let app = spawn_app(
        backend,
        Config {
            data_roots: vec![dir.to_path_buf()],
            admin_token: Some(ADMIN.into()),
            worker_token: Some(WORKER.into()),
            annotator_token: Some(ANNOTATOR.into()),
            ..config
        },
    )
    .await?;
    let admin = Client::new(&app.base, Some(ADMIN.into())).unwrap();
    let id = admin
        .submit(&SubmitDataset {
            artifacts: Some(dir.join("artifacts").display().to_string()),
            ..SubmitDataset::new(
                "review",
                dir.join("instances.json").display().to_string(),
                dir.join("images").display().to_string(),
            )
        })
        .await
        .unwrap()
        .id;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let worker = tokio::spawn(la3d_worker::run(
        WorkerConfig {
            token: Some(WORKER.into()),
            idle_poll: Duration::from_millis(20),
            ..WorkerConfig::new(&app.base)
        },
        async {
            let _ = stopped.await;
        },
    ));
    let started = std::time::Instant::now();
    while admin.progress(id).await.unwrap().state != DatasetState::Done {
        assert!(started.elapsed() < Duration::from_secs(120), "labelling");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let _ = stop.send(());
    worker.await.unwrap().unwrap();
    Some((app, admin, id, dir))
}

async fn a_review_round_trip(backend: Backend) {
    let Some((app, admin, id, _dir)) = labelled(backend, Config::default()).await else {
        return;
    };
    assert_eq!(admin.open_review(id).await.unwrap().jobs, 4);

    // The annotator reads and reviews; it cannot submit, cancel or retry.
    let alice = Client::new(&app.base, Some(ANNOTATOR.into())).unwrap();
    assert_eq!(alice.progress(id).await.unwrap().id, id);
    for refused in [
        alice.cancel(id).await.map(|_| ()),
        alice.retry_failed(id, None).await.map(|_| ()),
        alice.open_review(id).await.map(|_| ()),
    ] {
        assert_eq!(refused.unwrap_err().status(), Some(403));
    }

    // Lowest score first; a second annotator gets another image.
    let claim = |who: &str| ReviewClaimBody {
        annotator: who.into(),
        order: ReviewOrder::Score,
        image: None,
        reopen: false,
    };
    let mine = alice
        .claim_review(id, &claim("alice"))
        .await
        .unwrap()
        .image
        .unwrap();
    let token = mine.lease_token.clone().unwrap();
    let bobs = alice
        .claim_review(id, &claim("bob"))
        .await
        .unwrap()
        .image
        .unwrap();
    assert_ne!(
        mine.image_id, bobs.image_id,
        "two annotators never hold one image"
    );
    let scores: Vec<f64> = mine.boxes.iter().filter_map(|b| b.score).collect();
    let bob_scores: Vec<f64> = bobs.boxes.iter().filter_map(|b| b.score).collect();
    let low = |s: &[f64]| s.iter().copied().fold(f64::INFINITY, f64::min);
    assert!(
        low(&scores) <= low(&bob_scores),
        "{scores:?} then {bob_scores:?}"
    );

    // Nudge the first box 0.1 m along its own x with the geometry's edit: stored exactly.
    let first = mine.boxes.iter().find(|b| b.current.is_some()).unwrap();
    let moved = apply(
        &to_box(first.current.as_ref().unwrap()),
        &BoxEdit::Nudge {
            axis: LocalAxis::X,
            by_m: 0.1,
        },
    )
    .unwrap();
    let after = change(
        &alice,
        id,
        &mine,
        &token,
        ReviewChange::Edit {
            annotation_id: first.annotation_id,
            new_box: from_box(&moved),
        },
    )
    .await
    .unwrap();
    assert_eq!(after.version, mine.version + 1);
    let stored = alice.review_image(id, mine.image_id).await.unwrap();
    let b = stored
        .boxes
        .iter()
        .find(|b| b.annotation_id == first.annotation_id)
        .unwrap();
    assert_eq!((b.status, b.edits), (BoxStatus::Refined, 1));
    assert_eq!(b.current.unwrap(), from_box(&moved));
    assert_eq!(
        b.pseudo, first.pseudo,
        "the pipeline's box is kept beside it"
    );
    let shift = to_box(&b.current.unwrap()).center_in_cam
        - to_box(first.current.as_ref().unwrap()).center_in_cam;
    assert!((shift.norm() - 0.1).abs() < 1e-12);

    // A page still on the old version: 409 stale_version, nothing changed.
    let stale = change(
        &alice,
        id,
        &mine,
        &token,
        ReviewChange::Accept {
            annotation_id: first.annotation_id,
        },
    )
    .await;
    let e = stale.unwrap_err();
    assert_eq!((e.status(), e.code()), (Some(409), Some("stale_version")));
    // Someone else's lease: 409 lease_lost.
    let e = change(
        &alice,
        id,
        &bobs,
        &token,
        ReviewChange::Discard {
            reason: DiscardReason::NoValidObject,
        },
    )
    .await
    .unwrap_err();
    assert_eq!((e.status(), e.code()), (Some(409), Some("lease_lost")));
    // A box that is not a box: 400.
    let mut skew = from_box(&moved);
    skew.r_cam[0][0] = 2.0;
    let e = change(
        &alice,
        id,
        &after,
        &token,
        ReviewChange::Edit {
            annotation_id: first.annotation_id,
            new_box: skew,
        },
    )
    .await
    .unwrap_err();
    assert_eq!(e.status(), Some(400));

    // Reject, discard, undo both, redo one.
    let r = change(
        &alice,
        id,
        &after,
        &token,
        ReviewChange::Reject {
            annotation_id: first.annotation_id,
            reason: RejectReason::Reflection,
            text: None,
        },
    )
    .await
    .unwrap();
    let rb = r
        .boxes
        .iter()
        .find(|b| b.annotation_id == first.annotation_id)
        .unwrap();
    assert_eq!(
        (rb.status, rb.reason.as_deref()),
        (BoxStatus::Rejected, Some("reflection"))
    );
    let d = change(
        &alice,
        id,
        &r,
        &token,
        ReviewChange::Discard {
            reason: DiscardReason::WrongGeometry,
        },
    )
    .await
    .unwrap();
    assert_eq!(d.discarded, Some(DiscardReason::WrongGeometry));
    // A discarded image's boxes stay as they are until it is taken back.
    let e = change(
        &alice,
        id,
        &d,
        &token,
        ReviewChange::Accept {
            annotation_id: first.annotation_id,
        },
    )
    .await
    .unwrap_err();
    assert_eq!(
        (e.status(), e.code()),
        (Some(409), Some("discarded")),
        "{e}"
    );
    let u1 = change(&alice, id, &d, &token, ReviewChange::Undo)
        .await
        .unwrap();
    let u2 = change(&alice, id, &u1, &token, ReviewChange::Undo)
        .await
        .unwrap();
    assert_eq!(u2.discarded, None);
    let ub = u2
        .boxes
        .iter()
        .find(|b| b.annotation_id == first.annotation_id)
        .unwrap();
    assert_eq!(ub.status, BoxStatus::Refined);
    assert!(u2.can_redo);
    let re = change(&alice, id, &u2, &token, ReviewChange::Redo)
        .await
        .unwrap();
    let rb = re
        .boxes
        .iter()
        .find(|b| b.annotation_id == first.annotation_id)
        .unwrap();
    assert_eq!(rb.status, BoxStatus::Rejected);

    // Renew, then submit: the image leaves the lease, and a claim never hands it out again.
    assert!(alice
        .renew_review(id, mine.image_id, &token)
        .await
        .unwrap()
        .lease_expires_ms
        .is_some());
    alice
        .submit_review(
            id,
            mine.image_id,
            &ReviewSubmitBody {
                token: token.clone(),
                version: re.version,
                time_ms: 4200,
            },
        )
        .await
        .unwrap();
    let e = alice
        .renew_review(id, mine.image_id, &token)
        .await
        .unwrap_err();
    assert_eq!(e.code(), Some("lease_lost"));
    // A submitted image comes back only when asked for by name with `reopen`.
    let named = |reopen: bool| ReviewClaimBody {
        annotator: "alice".into(),
        order: ReviewOrder::Score,
        image: Some(mine.image_id),
        reopen,
    };
    assert!(alice
        .claim_review(id, &named(false))
        .await
        .unwrap()
        .image
        .is_none());
    let e = alice
        .claim_review(
            id,
            &ReviewClaimBody {
                image: None,
                ..named(true)
            },
        )
        .await
        .unwrap_err();
    assert_eq!(e.status(), Some(400));
    let reopened = alice
        .claim_review(id, &named(true))
        .await
        .unwrap()
        .image
        .expect("the submitted image, reopened");
    assert_eq!(reopened.version, re.version + 1);
    alice
        .submit_review(
            id,
            mine.image_id,
            &ReviewSubmitBody {
                token: reopened.lease_token.clone().unwrap(),
                version: reopened.version,
                time_ms: 800,
            },
        )
        .await
        .unwrap();
    let mut seen = vec![bobs.image_id];
    while let Some(next) = alice.claim_review(id, &claim("carl")).await.unwrap().image {
        assert_ne!(next.image_id, mine.image_id);
        seen.push(next.image_id);
    }
    assert_eq!(seen.len(), 3);

    // Bob refines a box of the image he holds.
    let bob_token = bobs.lease_token.clone().unwrap();
    let theirs = bobs.boxes.iter().find(|b| b.current.is_some()).unwrap();
    let grown = apply(
        &to_box(theirs.current.as_ref().unwrap()),
        &BoxEdit::Resize {
            axis: LocalAxis::Y,
            by_m: 0.2,
            anchor: la3d_geometry::box_edit::Anchor::NegativeFace,
        },
    )
    .unwrap();
    change(
        &alice,
        id,
        &bobs,
        &bob_token,
        ReviewChange::Edit {
            annotation_id: theirs.annotation_id,
            new_box: from_box(&grown),
        },
    )
    .await
    .unwrap();
    // Flagged unsure for a second look: its status stays, the flag goes with it.
    let bobs_now = alice.review_image(id, bobs.image_id).await.unwrap();
    let flagged = change(
        &alice,
        id,
        &bobs_now,
        &bob_token,
        ReviewChange::Flag {
            annotation_id: theirs.annotation_id,
            unsure: true,
        },
    )
    .await
    .unwrap();
    let f = flagged
        .boxes
        .iter()
        .find(|b| b.annotation_id == theirs.annotation_id)
        .unwrap();
    assert!(f.unsure && f.status == BoxStatus::Refined, "{f:?}");

    // The refined export: the rejected box left out, the refined one as edited (its
    // corners rebuilt from it), every box with its provenance; the pseudo export unchanged.
    let read =
        |bytes: bytes::Bytes| -> serde_json::Value { serde_json::from_slice(&bytes).unwrap() };
    let pseudo = read(admin.export_bytes(id).await.unwrap());
    // Every exported box carries its dataset score over the export's boxes beside its own
    // score; the review's order used the dataset scores.
    let mut file =
        la3d_formats::coco3d::parse_coco3d("pseudo export", &serde_json::to_vec(&pseudo).unwrap())
            .unwrap();
    let exported: Vec<Option<f64>> = file
        .annotations
        .iter()
        .map(la3d_pipeline::dataset_score::of)
        .collect();
    for a in &mut file.annotations {
        assert!(a.diagnostics.as_ref().unwrap()["image_scale"]["factor"].is_f64());
        assert_eq!(a.score, a.diagnostics.as_ref().unwrap()["score"].as_f64());
        a.diagnostics.as_mut().unwrap()["dataset_score"] = serde_json::Value::Null;
    }
    let own: Vec<Option<f64>> = file.annotations.iter().map(|a| a.score).collect();
    la3d_pipeline::dataset_score::rescore(
        file.annotations.iter_mut(),
        &la3d_pipeline::PipelineConfig::default(),
    );
    let recomputed: Vec<Option<f64>> = file
        .annotations
        .iter()
        .map(la3d_pipeline::dataset_score::of)
        .collect();
    assert!(exported.iter().all(Option::is_some));
    assert_eq!(exported, recomputed);
    assert_ne!(exported, own, "the dataset score is not the box's own");
    for b in &mine.boxes {
        let in_export = file
            .annotations
            .iter()
            .find(|a| a.coco_annotation_id == u64::try_from(b.annotation_id).ok())
            .and_then(la3d_pipeline::dataset_score::of);
        assert_eq!(b.score, in_export, "annotation {}", b.annotation_id);
    }
    let refined: serde_json::Value = {
        let url = format!("{}/v1/datasets/{id}/export?labels=refined", app.base);
        reqwest::Client::new()
            .get(url)
            .bearer_auth(ANNOTATOR)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap()
    };
    // Only the images submitted in the review: alice's (bob's is still held).
    let (status, _, only) = get(
        &app.base,
        &format!("/v1/datasets/{id}/export?labels=refined&reviewed=only"),
    )
    .await;
    assert_eq!(status, 200);
    let only: serde_json::Value = serde_json::from_slice(&only).unwrap();
    let kept: Vec<&serde_json::Value> = only["images"].as_array().unwrap().iter().collect();
    assert_eq!(kept.len(), 1, "{kept:?}");
    assert_eq!(kept[0]["coco_image_id"], mine.image_id);
    let kept_id = kept[0]["id"].clone();
    assert!(!only["annotations"].as_array().unwrap().is_empty());
    assert!(only["annotations"]
        .as_array()
        .unwrap()
        .iter()
        .all(|a| a["image_id"] == kept_id));
    for bad in ["reviewed=all&labels=refined", "reviewed=only"] {
        let (status, _, _) = get(&app.base, &format!("/v1/datasets/{id}/export?{bad}")).await;
        assert_eq!(status, 400, "{bad}");
    }
    let by_coco = |doc: &serde_json::Value, ann: i64| {
        doc["annotations"]
            .as_array()
            .unwrap()
            .iter()
            .find(|a| a["coco_annotation_id"] == ann)
            .cloned()
    };
    assert!(by_coco(&pseudo, first.annotation_id).is_some());
    assert!(
        by_coco(&refined, first.annotation_id).is_none(),
        "rejected: left out"
    );
    let edited = by_coco(&refined, theirs.annotation_id).unwrap();
    assert_eq!(edited["diagnostics"]["review"]["status"], "refined");
    assert_eq!(edited["diagnostics"]["review"]["annotator"], "bob");
    assert_eq!(edited["diagnostics"]["review"]["edits"], 1);
    assert_eq!(edited["diagnostics"]["review"]["unsure"], true);
    let dims = edited["dimensions"].as_array().unwrap();
    assert!((dims[1].as_f64().unwrap() - grown.dimensions_whl_m[1]).abs() < 1e-12);
    let corner0 = edited["bbox3D_cam"][0].as_array().unwrap();
    let want = grown.corners()[0];
    assert!((corner0[1].as_f64().unwrap() - want.y).abs() < 1e-9);
    assert_eq!(
        refined["annotations"].as_array().unwrap().len() + 1,
        pseudo["annotations"].as_array().unwrap().len()
    );
    let untouched = refined["annotations"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|a| a["diagnostics"]["review"]["status"] == "pseudo")
        .count();
    assert_eq!(
        untouched + 2,
        pseudo["annotations"].as_array().unwrap().len()
    );
    // The report: one rejected (a reflection), one refined, one image done in 4.2 s and
    // then 0.8 s more, reopened.
    let report = alice.review_report(id).await.unwrap();
    let all = report.boxes.last().unwrap();
    assert_eq!(all.category, "all");
    assert_eq!((all.rejected, all.refined, all.added), (1, 1, 0));
    assert_eq!(all.unsure, 1);
    let boxed_in_review = refined["annotations"].as_array().unwrap().len() as i64 + 1;
    assert_eq!(
        all.pseudo + all.accepted + all.refined + all.rejected,
        boxed_in_review
    );
    assert_eq!(report.reject_reasons.get("reflection"), Some(&1));
    assert_eq!(
        (report.images, report.images_done, report.time_ms),
        (4, 1, 5000)
    );
    assert_eq!(report.ms_per_image, Some(5000.0));

    // The pseudo labels scored against the review on the one submitted image: its kept
    // boxes are the pipeline's own (IoU 1), the rejected one a false positive. The same
    // numbers as la3d-eval on files made here from the pseudo export alone: the image's
    // boxes as predictions, all but the rejected one as ground truth.
    let q = report.quality.clone().expect("a submitted image is scored");
    let with_box = mine.boxes.iter().filter(|b| b.current.is_some()).count() as i64;
    assert_eq!(
        (q.images, q.ground_truth, q.predictions),
        (1, with_box - 1, with_box)
    );
    assert!((q.mean_iou.unwrap() - 1.0).abs() < 1e-9, "{:?}", q.mean_iou);
    let pseudo_file: la3d_formats::coco3d::Coco3dFile =
        serde_json::from_value(pseudo.clone()).unwrap();
    let mut pred = pseudo_file.clone();
    pred.images
        .retain(|i| i.coco_image_id == Some(mine.image_id as u64));
    let kept = pred.images[0].id;
    pred.annotations.retain(|a| a.image_id == kept);
    let mut truth = pred.clone();
    truth
        .annotations
        .retain(|a| a.coco_annotation_id != Some(first.annotation_id as u64));
    let (expected, _) = la3d_eval::omni3d::evaluate_3d(
        &truth,
        &la3d_formats::coco3d::Predictions::Coco3d(pred),
        &la3d_eval::omni3d::Options::default(),
    );
    assert_eq!(
        (q.ap3d, q.ap3d_25, q.ar3d),
        (
            expected.summary.AP,
            expected.summary.AP25,
            expected.summary.AR3D
        )
    );
    assert!(q.ar3d > 99.999, "every kept box is found: {}", q.ar3d);
    let bad = reqwest::Client::new()
        .get(format!("{}/v1/datasets/{id}/export?labels=mine", app.base))
        .bearer_auth(ADMIN)
        .send()
        .await
        .unwrap();
    assert_eq!(bad.status().as_u16(), 400);
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sqlite_review_round_trip() {
    a_review_round_trip(Backend::Sqlite).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_review_round_trip() {
    a_review_round_trip(Backend::Postgres).await;
}

/// A GET with the annotator's token: status, content type, body.
/// The next image to review in image-id order, leased to `who`.
/// The pseudo export's image records.
async fn export_images(base: &str, id: i64) -> Vec<serde_json::Value> {
    let bytes = get(base, &format!("/v1/datasets/{id}/export")).await.2;
    let export: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
    export["images"].as_array().unwrap().clone()
}

async fn claim_by_image_id(client: &Client, id: i64, who: &str) -> Option<ImageReview> {
    client
        .claim_review(
            id,
            &ReviewClaimBody {
                annotator: who.into(),
                order: ReviewOrder::Image,
                image: None,
                reopen: false,
            },
        )
        .await
        .unwrap()
        .image
}

async fn get(app_base: &str, path: &str) -> (u16, String, Vec<u8>) {
    let r = reqwest::Client::new()
        .get(format!("{app_base}{path}"))
        .bearer_auth(ANNOTATOR)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    let kind = r
        .headers()
        .get("content-type")
        .map(|v| v.to_str().unwrap().to_string())
        .unwrap_or_default();
    (status, kind, r.bytes().await.unwrap().to_vec())
}

/// The page's data: the scene as points (every one on its pixel through the image's K, at
/// most as many as asked for), the source image, the page and its libraries; and the fit,
/// made on the full-resolution points.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_scene_as_points_the_page_and_the_fit() {
    let no_install = la3d_testkit::temp_dir("review-no-install");
    let Some((app, admin, id, dir)) = labelled(
        Backend::Sqlite,
        Config {
            web_assets: Some(no_install.to_path_buf()),
            ..Config::default()
        },
    )
    .await
    else {
        return;
    };
    admin.open_review(id).await.unwrap();
    let alice = Client::new(&app.base, Some(ANNOTATOR.into())).unwrap();
    let mine = claim_by_image_id(&alice, id, "alice")
        .await
        .expect("an image to review");
    let image = mine.image_id;
    let export: serde_json::Value =
        serde_json::from_slice(&admin.export_bytes(id).await.unwrap()).unwrap();
    let record = export["images"]
        .as_array()
        .unwrap()
        .iter()
        .find(|i| i["coco_image_id"] == image)
        .unwrap()
        .clone();
    let k: [[f64; 3]; 3] = serde_json::from_value(record["K"].clone()).unwrap();
    let (w, h) = (
        record["width"].as_u64().unwrap() as u32,
        record["height"].as_u64().unwrap() as u32,
    );

    let (status, kind, bytes) = get(
        &app.base,
        &format!("/v1/datasets/{id}/images/{image}/points?max_points=5000"),
    )
    .await;
    assert_eq!((status, kind.as_str()), (200, "application/octet-stream"));
    let small = la3d_api::PointCloud::from_bytes(&bytes).unwrap();
    assert_eq!((small.width, small.height, small.k), (w, h, k));
    assert!(small.positions.len() <= 5000 && small.positions.len() > 1000);
    let cells = u64::from(w.div_ceil(small.stride)) * u64::from(h.div_ceil(small.stride));
    let finer = u64::from(w.div_ceil(small.stride - 1)) * u64::from(h.div_ceil(small.stride - 1));
    assert!(
        cells <= 5000 && finer > 5000,
        "the smallest stride within the budget"
    );
    for p in &small.positions {
        let [x, y, z] = p.map(f64::from);
        assert!(z > 0.0);
        let (u, v) = (
            (k[0][0] * x + k[0][1] * y + k[0][2] * z) / z,
            (k[1][1] * y + k[1][2] * z) / z,
        );
        let s = f64::from(small.stride);
        assert!(
            (u / s - (u / s).round()).abs() * s < 1e-2
                && (v / s - (v / s).round()).abs() * s < 1e-2,
            "a point at ({u}, {v}) is not on the stride-{s} pixel grid"
        );
    }
    let (_, _, bytes) = get(
        &app.base,
        &format!("/v1/datasets/{id}/images/{image}/points?max_points=4000000"),
    )
    .await;
    let full = la3d_api::PointCloud::from_bytes(&bytes).unwrap();
    assert_eq!(full.stride, 1);
    let (status, _, bad) = get(
        &app.base,
        &format!("/v1/datasets/{id}/images/{image}/points?max_points=0"),
    )
    .await;
    assert_eq!(status, 400, "{}", String::from_utf8_lossy(&bad));

    let (status, kind, png) = get(
        &app.base,
        &format!("/v1/datasets/{id}/images/{image}/image.png"),
    )
    .await;
    assert_eq!((status, kind.as_str()), (200, "image/png"));
    assert_eq!(&png[1..4], b"PNG");
    let be = |i: usize| u32::from_be_bytes([png[i], png[i + 1], png[i + 2], png[i + 3]]);
    assert_eq!((be(16), be(20)), (w, h));

    // The fit: the server's box is la3d-geometry's fit on every pixel's point.
    let b = mine
        .boxes
        .iter()
        .find(|b| b.current.is_some())
        .unwrap()
        .clone();
    let token = mine.lease_token.clone().unwrap();
    let after = change(
        &alice,
        id,
        &mine,
        &token,
        ReviewChange::Fit {
            annotation_id: b.annotation_id,
        },
    )
    .await
    .unwrap();
    let fitted = after
        .boxes
        .iter()
        .find(|x| x.annotation_id == b.annotation_id)
        .unwrap();
    assert_eq!(fitted.status, BoxStatus::Refined);
    let points: Vec<Point3<f64>> = full
        .positions
        .iter()
        .map(|p| Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])))
        .collect();
    // The fit knows the scene's ground and camera and the object's mask box, as the
    // scene and object jobs stored them.
    let rows = la3d_store::Reports::image_results(&*app.store, id, image)
        .await
        .unwrap();
    let scene: la3d_pipeline::jobs::SceneResult = serde_json::from_value(
        rows.iter()
            .find(|r| r.kind == la3d_store::JobKind::Scene)
            .unwrap()
            .result
            .clone(),
    )
    .unwrap();
    let ground = scene.summary.ground.map(|[a, b, c, d]| {
        let n = la3d_geometry::Vector3::new(a, b, c);
        la3d_geometry::plane::Plane {
            normal: n / n.norm(),
            offset_m: d / n.norm(),
        }
    });
    let camera = la3d_geometry::PinholeCamera::from_k(k, w, h).unwrap();
    let annotation = export["annotations"]
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["coco_annotation_id"] == b.annotation_id)
        .unwrap();
    let mask: [f64; 4] = serde_json::from_value(annotation["bbox2D_tight"].clone()).unwrap();
    let context = la3d_geometry::box_edit::FitContext {
        ground,
        camera: Some(&camera),
        mask_box_xyxy: Some(mask),
    };
    let expected = la3d_geometry::box_edit::fit_to_points(
        &to_box(b.current.as_ref().unwrap()),
        &points,
        &context,
    )
    .unwrap();
    assert_eq!(fitted.current.unwrap(), from_box(&expected));

    // A box added for an annotation the pipeline gave none is in the refined export, with
    // the annotation's COCO box as its 2D box and a fresh id.
    let mut held = after.clone();
    let mut held_token = token.clone();
    let missing = loop {
        if let Some(m) = held.boxes.iter().find(|b| b.current.is_none()) {
            break m.annotation_id;
        }
        let next = claim_by_image_id(&alice, id, "alice")
            .await
            .expect("the dataset has an annotation without a box");
        held_token = next.lease_token.clone().unwrap();
        held = next;
    };
    // The box to start from: the annotation's COCO box at the depth of the scene's points
    // inside its mask. Its front face projects onto the COCO box.
    let coco: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("instances.json")).unwrap()).unwrap();
    let record = coco["annotations"]
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["id"] == missing)
        .unwrap()
        .clone();
    let [x, y, bw, bh]: [f64; 4] = serde_json::from_value(record["bbox"].clone()).unwrap();
    let start = alice
        .review_start_box(id, held.image_id, missing)
        .await
        .unwrap();
    let image_record = export_images(&app.base, id)
        .await
        .into_iter()
        .find(|i| i["coco_image_id"] == held.image_id)
        .unwrap();
    let k: [[f64; 3]; 3] = serde_json::from_value(image_record["K"].clone()).unwrap();
    let [cx, cy, cz] = start.center_cam;
    let [d, h_m, w_m] = start.dimensions;
    let front = cz - d / 2.0;
    let project = |px: f64, py: f64| {
        (
            k[0][0] * px / front + k[0][2],
            k[1][1] * py / front + k[1][2],
        )
    };
    let (u0, v0) = project(cx - w_m / 2.0, cy - h_m / 2.0);
    let (u1, v1) = project(cx + w_m / 2.0, cy + h_m / 2.0);
    for (got, want) in [(u0, x), (v0, y), (u1, x + bw), (v1, y + bh)] {
        assert!((got - want).abs() < 1e-6, "{got} vs {want}: {start:?}");
    }
    assert!(front > 0.5 && front < 100.0, "{start:?}");
    assert_eq!(
        start.r_cam,
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    );
    let e = alice
        .review_start_box(id, held.image_id, 999_999)
        .await
        .unwrap_err();
    assert_eq!(
        (e.status(), e.code()),
        (Some(404), Some("not_found")),
        "{e}"
    );
    let drawn = start;
    change(
        &alice,
        id,
        &held,
        &held_token,
        ReviewChange::Add {
            annotation_id: missing,
            new_box: drawn,
        },
    )
    .await
    .unwrap();
    let refined: serde_json::Value = serde_json::from_slice(
        &get(
            &app.base,
            &format!("/v1/datasets/{id}/export?labels=refined"),
        )
        .await
        .2,
    )
    .unwrap();
    let annotations = refined["annotations"].as_array().unwrap();
    let added = annotations
        .iter()
        .find(|a| a["coco_annotation_id"] == missing)
        .expect("the added box is exported");
    assert_eq!(added["diagnostics"]["review"]["status"], "added");
    assert_eq!(added["center_cam"], serde_json::json!(drawn.center_cam));
    assert_eq!(
        added["bbox2D_tight"],
        serde_json::json!([x, y, x + bw, y + bh])
    );
    let ids: std::collections::BTreeSet<u64> = annotations
        .iter()
        .map(|a| a["id"].as_u64().unwrap())
        .collect();
    assert_eq!(ids.len(), annotations.len(), "annotation ids are unique");

    // The page and its script are served; its libraries come only from the deployment's
    // npm install, by name, and a missing install says how to make one.
    let (status, kind, html) = get(&app.base, "/review").await;
    assert_eq!((status, kind.as_str()), (200, "text/html; charset=utf-8"));
    assert!(String::from_utf8_lossy(&html).contains("/review/review.js"));
    assert_eq!(get(&app.base, "/review/review.js").await.0, 200);
    let (status, _, missing) = get(&app.base, "/review/lib/three.module.min.js").await;
    assert_eq!(status, 503);
    assert!(String::from_utf8_lossy(&missing).contains("npm ci --prefix services/coordinator/web"));
    for name in ["package.json", "..%2F..%2FCargo.toml", "three.js"] {
        assert_eq!(
            get(&app.base, &format!("/review/lib/{name}")).await.0,
            404,
            "{name}"
        );
    }
    app.stop().await;
}

/// An edit at version v and a reject at v+1 sent at once: the edit is acknowledged, and the
/// reject (once it applies, at once or after a 409 sent again) keeps the edit's box. Before,
/// the reject was built from a read made before the edit committed and put the old box back
/// (23 of 23 trials).
async fn an_edit_and_a_reject_sent_at_once_keep_the_edit(backend: Backend) {
    let Some((app, admin, id, _dir)) = labelled(backend, Config::default()).await else {
        return;
    };
    admin.open_review(id).await.unwrap();
    let alice = Client::new(&app.base, Some(ANNOTATOR.into())).unwrap();
    let mut image = claim_by_image_id(&alice, id, "alice").await.unwrap();
    let token = image.lease_token.clone().unwrap();
    let target = image
        .boxes
        .iter()
        .find(|b| b.current.is_some())
        .unwrap()
        .annotation_id;
    let mut both_at_once = 0;
    for trial in 0..20 {
        let b = image
            .boxes
            .iter()
            .find(|b| b.annotation_id == target)
            .unwrap();
        let moved = from_box(
            &apply(
                &to_box(b.current.as_ref().unwrap()),
                &BoxEdit::Nudge {
                    axis: LocalAxis::X,
                    by_m: 0.01,
                },
            )
            .unwrap(),
        );
        let body = |version: i64, change: ReviewChange| ReviewChangeBody {
            token: token.clone(),
            version,
            change,
        };
        let edit = body(
            image.version,
            ReviewChange::Edit {
                annotation_id: target,
                new_box: moved,
            },
        );
        let reject = |version| {
            body(
                version,
                ReviewChange::Reject {
                    annotation_id: target,
                    reason: RejectReason::Reflection,
                    text: None,
                },
            )
        };
        let ahead = reject(image.version + 1);
        let (edited, rejected) = tokio::join!(
            alice.change_review(id, image.image_id, &edit),
            alice.change_review(id, image.image_id, &ahead),
        );
        let edited = edited.unwrap_or_else(|e| panic!("trial {trial}: the edit: {e}"));
        image = match rejected {
            Ok(r) => {
                both_at_once += 1;
                r
            }
            Err(e) if e.code() == Some("stale_version") => alice
                .change_review(id, image.image_id, &reject(edited.version))
                .await
                .unwrap(),
            Err(e) => panic!("trial {trial}: the reject: {e}"),
        };
        let stored = alice.review_image(id, image.image_id).await.unwrap();
        let b = stored
            .boxes
            .iter()
            .find(|b| b.annotation_id == target)
            .unwrap();
        assert_eq!(
            (b.status, b.current),
            (BoxStatus::Rejected, Some(moved)),
            "trial {trial}: the acknowledged edit's box stays"
        );
        image = stored;
    }
    println!("{both_at_once} of 20 trials had both changes answered 200 at once");
}

/// A box is what an object can be: sizes from 5 mm to 500 m, the centre in front of the
/// camera and within 1 km. Anything else is refused with 400 naming the field. And a box
/// stored beyond that (past the API, as a store written before the bounds holds one)
/// leaves the refined export and the report whole: before, a box of 1e308 m made the
/// export write `null` and the report answer 500 for good.
async fn boxes_are_bounded_and_the_export_and_report_stay_whole(backend: Backend) {
    use la3d_store::review::{BoxState, Review, ReviewTarget, ReviewWrite};

    let Some((app, admin, id, _dir)) = labelled(backend, Config::default()).await else {
        return;
    };
    admin.open_review(id).await.unwrap();
    let alice = Client::new(&app.base, Some(ANNOTATOR.into())).unwrap();
    let image = claim_by_image_id(&alice, id, "alice").await.unwrap();
    let token = image.lease_token.clone().unwrap();
    let first = image.boxes.iter().find(|b| b.current.is_some()).unwrap();
    let good = first.current.unwrap();
    let with = |f: &dyn Fn(&mut CameraBox)| {
        let mut b = good;
        f(&mut b);
        b
    };
    let refused = [
        (with(&|b| b.dimensions = [1e308; 3]), "box.dimensions"),
        (with(&|b| b.dimensions[1] = 1e-300), "box.dimensions"),
        (
            with(&|b| b.center_cam = [1e308, 1e308, 1e308]),
            "box.center_cam",
        ),
        (with(&|b| b.center_cam[2] = -2.0), "box.center_cam"),
        (with(&|b| b.center_cam[2] = 0.0), "box.center_cam"),
        (with(&|b| b.center_cam[0] = 5000.0), "box.center_cam"),
    ];
    for (new_box, field) in refused {
        let e = change(
            &alice,
            id,
            &image,
            &token,
            ReviewChange::Edit {
                annotation_id: first.annotation_id,
                new_box,
            },
        )
        .await
        .unwrap_err();
        assert_eq!(e.status(), Some(400), "{new_box:?}: {e}");
        assert!(e.to_string().contains(field), "{new_box:?}: {e}");
    }
    assert_eq!(
        alice
            .review_image(id, image.image_id)
            .await
            .unwrap()
            .version,
        image.version,
        "nothing changed"
    );

    // A huge box stored past the API, the image submitted: export and report still answer.
    let huge = CameraBox {
        center_cam: [1e308; 3],
        dimensions: [1e308; 3],
        ..good
    };
    let write = ReviewWrite {
        dataset: id,
        image: image.image_id,
        token: &token,
        version: image.version,
        now_ms: la3d_coordinator::now_ms(),
    };
    let version = app
        .store
        .change_review(
            &write,
            &ReviewTarget::Box {
                annotation_id: first.annotation_id,
                after: BoxState {
                    status: "refined".into(),
                    current: Some(serde_json::to_value(huge).unwrap()),
                    reason: None,
                    annotator: Some("alice".into()),
                    edits: 1,
                    unsure: false,
                },
            },
        )
        .await
        .unwrap();
    alice
        .submit_review(
            id,
            image.image_id,
            &ReviewSubmitBody {
                token: token.clone(),
                version,
                time_ms: 1000,
            },
        )
        .await
        .unwrap();
    let mut refined = Vec::new();
    admin
        .export_labels_into(id, la3d_api::client::Labels::Refined, &mut refined)
        .await
        .unwrap();
    let refined: serde_json::Value = serde_json::from_slice(&refined).unwrap();
    let record = refined["annotations"]
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["coco_annotation_id"] == first.annotation_id)
        .unwrap();
    assert_eq!(
        record["diagnostics"]["review"]["status"], "invalid_edit",
        "{record}"
    );
    for a in refined["annotations"].as_array().unwrap() {
        for field in ["bbox2D_proj", "bbox3D_cam", "center_cam", "dimensions"] {
            assert!(
                !a[field].to_string().contains("null"),
                "annotation {}: {field} = {}",
                a["id"],
                a[field]
            );
        }
    }
    let report = alice.review_report(id).await.unwrap();
    assert_eq!(report.images_done, 1);
}

/// Hostile text and time, refused with 400 naming the field on both stores (before, a NUL
/// on PostgreSQL was a 503 `store_unavailable` marked transient, so clients retried bad
/// input; an 8 MB name was stored with every change; `time_ms` of i64::MAX wrapped the
/// report's time negative). And a discarded image's boxes leave the report's counts as
/// they leave the export.
async fn hostile_text_and_time_are_refused_and_discards_leave_the_counts(backend: Backend) {
    let Some((app, admin, id, dir)) = labelled(backend, Config::default()).await else {
        return;
    };
    admin.open_review(id).await.unwrap();
    let alice = Client::new(&app.base, Some(ANNOTATOR.into())).unwrap();
    let claim = |who: String| ReviewClaimBody {
        annotator: who,
        order: ReviewOrder::Image,
        image: None,
        reopen: false,
    };
    for (who, why) in [
        ("a\0b".to_string(), "NUL"),
        ("x".repeat(la3d_api::MAX_NAME_CHARS + 1), "at most 200"),
        ("  ".to_string(), "must not be empty"),
    ] {
        let e = alice.claim_review(id, &claim(who)).await.unwrap_err();
        assert_eq!(e.status(), Some(400), "{e}");
        assert!(
            e.to_string().contains("annotator") && e.to_string().contains(why),
            "{e}"
        );
    }
    let submitted = admin
        .submit(&SubmitDataset::new(
            "bad\0name",
            dir.join("instances.json").display().to_string(),
            dir.join("images").display().to_string(),
        ))
        .await
        .unwrap_err();
    assert_eq!(submitted.status(), Some(400), "{submitted}");
    let worker = Client::new(&app.base, Some(WORKER.into())).unwrap();
    let e = worker
        .claim(&la3d_api::ClaimBody {
            worker: "w\0".into(),
            kinds: vec![la3d_api::JobKind::Object],
            max: 1,
        })
        .await
        .unwrap_err();
    assert_eq!(e.status(), Some(400), "{e}");

    let mut image = claim_by_image_id(&alice, id, "alice").await.unwrap();
    let token = image.lease_token.clone().unwrap();
    let target = image.boxes[0].annotation_id;
    for text in [
        "no\0te".to_string(),
        "y".repeat(la3d_api::MAX_TEXT_CHARS + 1),
    ] {
        let e = change(
            &alice,
            id,
            &image,
            &token,
            ReviewChange::Reject {
                annotation_id: target,
                reason: RejectReason::Other,
                text: Some(text),
            },
        )
        .await
        .unwrap_err();
        assert_eq!(e.status(), Some(400), "{e}");
        assert!(e.to_string().contains("change.text"), "{e}");
    }
    let submit = |version: i64, time_ms: i64| ReviewSubmitBody {
        token: token.clone(),
        version,
        time_ms,
    };
    for time_ms in [i64::MAX, -1, la3d_api::MAX_REVIEW_TIME_MS + 1] {
        let e = alice
            .submit_review(id, image.image_id, &submit(image.version, time_ms))
            .await
            .unwrap_err();
        assert_eq!(e.status(), Some(400), "{time_ms}: {e}");
        assert!(e.to_string().contains("time_ms"), "{e}");
    }
    // Discard the image, submit it at the longest time allowed; the report leaves its
    // boxes out of the counts and its time stays what was sent.
    let boxes_here = image.boxes.len() as i64;
    image = change(
        &alice,
        id,
        &image,
        &token,
        ReviewChange::Discard {
            reason: DiscardReason::WrongGeometry,
        },
    )
    .await
    .unwrap();
    alice
        .submit_review(
            id,
            image.image_id,
            &submit(image.version, la3d_api::MAX_REVIEW_TIME_MS),
        )
        .await
        .unwrap();
    let report = alice.review_report(id).await.unwrap();
    let all = report.boxes.last().unwrap();
    let counted =
        all.pseudo + all.accepted + all.refined + all.rejected + all.added + all.without_box;
    let everything: i64 = {
        let mut n = 0;
        for i in 1..=report.images {
            if let Ok(r) = alice.review_image(id, i).await {
                n += r.boxes.len() as i64;
            }
        }
        n
    };
    assert_eq!(counted, everything - boxes_here, "{report:?}");
    assert_eq!(report.time_ms, la3d_api::MAX_REVIEW_TIME_MS);
    assert_eq!(report.images_discarded, 1);
}

/// The COCO file replaced after the submission by a link out of the data roots: opening
/// the review refuses to read it (the roots are checked at every read, not only at submit).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_coco_file_turned_into_a_link_out_of_the_roots_is_not_read() {
    let Some((_app, admin, id, dir)) = labelled(Backend::Sqlite, Config::default()).await else {
        return;
    };
    let elsewhere = la3d_testkit::temp_dir("review-elsewhere");
    let coco = dir.join("instances.json");
    std::fs::copy(&coco, elsewhere.join("instances.json")).unwrap();
    std::fs::remove_file(&coco).unwrap();
    std::os::unix::fs::symlink(elsewhere.join("instances.json"), &coco).unwrap();
    let err = admin.open_review(id).await.unwrap_err();
    assert_eq!(err.code(), Some("path_outside_roots"), "{err}");
    assert!(
        !err.to_string().contains(&*elsewhere.display().to_string()),
        "{err}"
    );
    // Put back, the same request reads it.
    std::fs::remove_file(&coco).unwrap();
    std::fs::copy(elsewhere.join("instances.json"), &coco).unwrap();
    admin.open_review(id).await.unwrap();
}

macro_rules! on_both_backends {
    ($($case:ident),* $(,)?) => {
        mod sqlite {
            $(
                #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
                async fn $case() {
                    super::$case(la3d_store::Backend::Sqlite).await;
                }
            )*
        }
        mod postgres {
            $(
                #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
                async fn $case() {
                    super::$case(la3d_store::Backend::Postgres).await;
                }
            )*
        }
    };
}

on_both_backends!(
    hostile_text_and_time_are_refused_and_discards_leave_the_counts,
    an_edit_and_a_reject_sent_at_once_keep_the_edit,
    boxes_are_bounded_and_the_export_and_report_stay_whole,
);
