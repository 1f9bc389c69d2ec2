//! End-to-end tests of the `la3d` binary.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::process::Command;

fn la3d() -> Command {
    Command::new(env!("CARGO_BIN_EXE_la3d"))
}

/// Runs the command, failing the test with its stderr unless it succeeds.
/// `la3d label --quiet` on a synthetic dataset folder's COCO file and artifacts.
fn label_artifacts(data: &std::path::Path, out: &std::path::Path) -> Command {
    let mut cmd = la3d();
    cmd.args(["label", "--quiet", "--coco"])
        .arg(data.join("instances.json"))
        .arg("--artifacts")
        .arg(data.join("artifacts"))
        .arg("--out")
        .arg(out);
    cmd
}

fn run_ok(cmd: &mut Command) -> std::process::Output {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

#[test]
fn help_lists_the_subcommands() {
    let out = la3d().arg("--help").output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    for sub in [
        "bench",
        "eval",
        "label",
        "pnp-trials",
        "quality",
        "render",
        "synth",
    ] {
        assert!(text.contains(sub), "--help does not list {sub}:\n{text}");
    }
}

/// Runs `la3d pnp-trials` for 5 small-far trials with seed 3 and returns the parsed output.
fn small_far_trials(path: &std::path::Path) -> serde_json::Value {
    run_ok(
        la3d()
            .args([
                "pnp-trials",
                "--regime",
                "small-far",
                "--trials",
                "5",
                "--seed",
                "3",
                "--out",
            ])
            .arg(path),
    );
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn pnp_trials_writes_trials_and_answers() {
    let dir = std::env::temp_dir().join(format!("la3d-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let data = small_far_trials(&dir.join("trials.json"));
    let trials = data["trials"].as_array().unwrap();
    assert_eq!(trials.len(), 5);
    assert_eq!(data["regime"], "small-far");
    assert_eq!(data["iterations"], 1000);
    for t in trials {
        assert_eq!(t["points_in_obj"].as_array().unwrap().len(), 500);
        assert!(t["la3d"]["t"].is_array(), "la3d found no pose: {t}");
    }
    // Same seed, same trials.
    let other = small_far_trials(&dir.join("again.json"));
    assert_eq!(data["trials"][4]["pixels"], other["trials"][4]["pixels"]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn an_unwritable_output_is_a_clear_error() {
    let out = la3d()
        .args([
            "pnp-trials",
            "--regime",
            "opencv",
            "--trials",
            "1",
            "--out",
            "/nonexistent-dir/x.json",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent-dir/x.json"), "{err}");
}

fn temp_dir(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("la3d-cli-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn eval_prints_the_table_and_writes_json_and_per_object_lines() {
    let dir = temp_dir("eval");
    let gt = la3d_eval::scenarios::ground_truth(12, 3, 5, 1);
    let la3d_formats::coco3d::Predictions::List(pred) =
        la3d_eval::scenarios::predictions(&gt, 2, 0.05, 2)
    else {
        unreachable!("the scenario writes a prediction list")
    };
    std::fs::write(dir.join("gt.json"), serde_json::to_vec(&gt).unwrap()).unwrap();
    std::fs::write(dir.join("pred.json"), serde_json::to_vec(&pred).unwrap()).unwrap();
    let out = run_ok(
        la3d()
            .arg("eval")
            .arg("--gt")
            .arg(dir.join("gt.json"))
            .arg("--pred")
            .arg(dir.join("pred.json"))
            .arg("--relative")
            .arg("--json")
            .arg(dir.join("report.json"))
            .arg("--per-object")
            .arg(dir.join("objects.jsonl")),
    );
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains("AP3D") && text.contains("relative layout"),
        "{text}"
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap();
    let ap = report["summary"]["AP"].as_f64().unwrap();
    assert!((0.0..=100.0).contains(&ap), "{ap}");
    assert_eq!(report["categories"].as_array().unwrap().len(), 5);
    assert!(report["relative"]["mean_scale"].is_number());
    let lines = std::fs::read_to_string(dir.join("objects.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), gt.annotations.len());
    let first: serde_json::Value = serde_json::from_str(lines.lines().next().unwrap()).unwrap();
    for key in [
        "image_id",
        "annotation_id",
        "category",
        "best_prediction_id",
        "iou3d",
        "iou2d",
    ] {
        assert!(
            first.get(key).is_some(),
            "per-object line lacks {key}: {first}"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn eval_names_the_file_record_and_field_of_bad_input() {
    let dir = temp_dir("eval-bad");
    let gt = la3d_eval::scenarios::ground_truth(2, 1, 2, 1);
    std::fs::write(dir.join("gt.json"), serde_json::to_vec(&gt).unwrap()).unwrap();
    let bad = r#"[{"image_id": 1000000, "category_id": 7, "score": 0.5, "bbox3D": [[0, 0, 1]]}]"#;
    std::fs::write(dir.join("pred.json"), bad).unwrap();
    // `la3d eval` on the ground truth and `pred`, which must fail; its standard error.
    let failing_eval = |pred: &str, extra: &[&str]| {
        let out = la3d()
            .arg("eval")
            .arg("--gt")
            .arg(dir.join("gt.json"))
            .arg("--pred")
            .arg(dir.join(pred))
            .args(extra)
            .output()
            .unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let err = failing_eval("pred.json", &[]);
    assert!(
        err.contains("pred.json: prediction entry 0: field `bbox3D`"),
        "{err}"
    );
    // A scan step of 0 would never end; it is refused with the range.
    let err = failing_eval("gt.json", &["--relative", "--relative-scale-step", "0"]);
    assert!(
        err.contains("--relative-scale-step") && err.contains("not between 0.001 and 1"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

use la3d_testkit::cameras_file as cameras;

/// Runs `la3d synth` into `out`, asserting success.
fn synth_into(out: &std::path::Path, images: u32, seed: u64, profile: &str) {
    run_ok(
        la3d()
            .args([
                "synth",
                "--images",
                &images.to_string(),
                "--seed",
                &seed.to_string(),
                "--profile",
                profile,
                "--out",
            ])
            .arg(out)
            .arg("--cameras")
            .arg(cameras()),
    );
}

#[test]
fn synth_writes_a_dataset_with_model_outputs() {
    let dir = temp_dir("synth");
    synth_into(&dir, 3, 2, "realistic");
    for f in [
        "instances.json",
        "coco3d_gt.json",
        "synth_truth.json",
        "images/000003.jpg",
        "artifacts/000001/cam_params.json",
        "artifacts/000001/relative_depth.npy",
        "artifacts/000001/metric_depth.npy",
        "artifacts/000001/objects/1.glb",
        "artifacts/000001/objects/1.matches.npy",
        "artifacts/000001/objects/1.elevation.json",
    ] {
        assert!(dir.join(f).is_file(), "{f} missing");
    }
    let missing = la3d()
        .args(["synth", "--images", "1", "--out"])
        .arg(&dir)
        .args(["--cameras", "/nonexistent/cameras.json"])
        .output()
        .unwrap();
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("/nonexistent/cameras.json"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn render_draws_the_worst_images_with_overlays_top_down_views_and_ply() {
    let dir = temp_dir("render");
    let data = dir.join("data");
    synth_into(&data, 3, 4, "clean");
    let pictures = dir.join("pictures");
    run_ok(
        la3d()
            .arg("render")
            .arg("--coco3d")
            .arg(data.join("coco3d_gt.json"))
            .arg("--images")
            .arg(&data)
            .arg("--artifacts")
            .arg(data.join("artifacts"))
            .arg("--gt")
            .arg(data.join("coco3d_gt.json"))
            .args(["--only", "worst:2", "--out"])
            .arg(&pictures),
    );
    let names: Vec<String> = std::fs::read_dir(&pictures)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .collect();
    assert_eq!(
        names.iter().filter(|n| n.ends_with("_boxes.png")).count(),
        2,
        "{names:?}"
    );
    assert_eq!(
        names.iter().filter(|n| n.ends_with("_topdown.png")).count(),
        2
    );
    assert_eq!(
        names.iter().filter(|n| n.ends_with("_scene.ply")).count(),
        2
    );
    let png = names.iter().find(|n| n.ends_with("_boxes.png")).unwrap();
    let bytes = std::fs::read(pictures.join(png)).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
    let bad = la3d()
        .arg("render")
        .arg("--coco3d")
        .arg(data.join("coco3d_gt.json"))
        .args(["--images", "/nonexistent", "--out"])
        .arg(&pictures)
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("cannot read /nonexistent"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn label_then_eval_on_a_synthetic_dataset() {
    let dir = temp_dir("label");
    let data = dir.join("data");
    synth_into(&data, 6, 5, "clean");
    run_ok(
        label_artifacts(&data, &dir.join("labels.json"))
            .arg("--report")
            .arg(dir.join("report.json")),
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap();
    let objects = report["objects"].as_u64().unwrap();
    let boxes = report["boxes"].as_u64().unwrap();
    let unlabelled = report["unlabelled"].as_array().unwrap();
    assert_eq!(
        boxes + unlabelled.len() as u64,
        objects,
        "every object has a box or a reason"
    );
    assert!(boxes > 0);
    assert!(unlabelled
        .iter()
        .all(|u| u["code"].is_string() && u["stage"].is_string()));
    run_ok(
        la3d()
            .arg("eval")
            .arg("--gt")
            .arg(data.join("coco3d_gt.json"))
            .arg("--pred")
            .arg(dir.join("labels.json"))
            .arg("--json")
            .arg(dir.join("eval.json")),
    );
    let e: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("eval.json")).unwrap()).unwrap();
    assert!(e["summary"]["AP15"].as_f64().unwrap() > 0.0);

    // --keep-truncated labels the objects the reference's selection skips at the border.
    let truncated = unlabelled
        .iter()
        .filter(|u| u["code"] == "truncated")
        .count();
    assert!(
        truncated > 0,
        "the dataset has border-cut objects: {unlabelled:?}"
    );
    run_ok(
        label_artifacts(&data, &dir.join("labels-all.json"))
            .arg("--keep-truncated")
            .arg("--report")
            .arg(dir.join("report-all.json")),
    );
    let all: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report-all.json")).unwrap())
            .unwrap();
    let skipped_again = all["unlabelled"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|u| u["code"] == "truncated")
        .count();
    assert_eq!(skipped_again, 0);
    assert!(
        all["boxes"].as_u64().unwrap() > boxes,
        "{} vs {boxes}",
        all["boxes"]
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn quality_prints_a_row_per_profile_and_variant() {
    let dir = temp_dir("quality");
    let json_path = dir.join("quality.json");
    let out = run_ok(
        la3d()
            .args(["quality", "--images", "3", "--seed", "2", "--cameras"])
            .arg(cameras())
            .arg("--json")
            .arg(&json_path),
    );
    let text = String::from_utf8(out.stdout).unwrap();
    // The JSON holds every printed row, with both reports per category.
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&json_path).unwrap()).unwrap();
    let json_rows = json.as_array().unwrap();
    assert_eq!(json_rows.len(), 3 * 13);
    for row in json_rows {
        for report in ["metric", "relative"] {
            let categories = row[report]["categories"].as_array().unwrap();
            assert!(!categories.is_empty(), "{row}");
            for key in ["ap3d", "ap25", "ap50", "ar3d"] {
                assert!(categories[0][key].is_number(), "{key}: {row}");
            }
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
    for profile in ["clean", "realistic", "hard"] {
        let rows: Vec<&str> = text.lines().filter(|l| l.starts_with(profile)).collect();
        assert_eq!(rows.len(), 13, "{text}");
        // (relative AP3D, relative AR3D) of a row: the third and second columns from the end.
        let relative_of = |row: &str| -> (f64, f64) {
            let v: Vec<&str> = row.split_whitespace().rev().collect();
            (v[2].parse().unwrap(), v[1].parse().unwrap())
        };
        for row in &rows {
            let (ap, ar) = relative_of(row);
            // AP averages precision over 101 recall points and is 0 past the last recall.
            assert!(ap <= ar + 1.0, "{row}");
        }
        let relative =
            |variant: &str| relative_of(rows.iter().find(|r| r.contains(variant)).unwrap());
        let (tied, bound) = relative("truth x s, scores tied");
        let (ranked, ranked_bound) = relative("truth x s, ranked by IoU");
        assert!(ranked >= tied, "{text}");
        assert_eq!(bound, ranked_bound, "a ranking changed recall: {text}");
    }
}

/// The main job from a fresh clone: `la3d demo` run in a folder outside the repository,
/// with no shared data reachable, still generates, labels, scores and prints the quality
/// table, and its world is the one drawn from COCO3D val's camera file.
#[test]
fn the_demo_runs_from_a_folder_with_nothing_beside_it() {
    let dir = temp_dir("demo-elsewhere");
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .canonicalize()
        .unwrap();
    assert!(
        !dir.canonicalize().unwrap().starts_with(&repo),
        "the test folder must be outside the repository"
    );
    let out = run_ok(la3d().current_dir(&dir).args([
        "demo",
        "--images",
        "3",
        "--seed",
        "4",
        "--quality-images",
        "1",
    ]));
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(!text.contains("--cameras"), "{text}");
    for expected in [
        "$ la3d synth",
        "$ la3d label",
        "$ la3d eval",
        "$ la3d quality",
        "AP3D",
    ] {
        assert!(text.contains(expected), "no {expected:?} in:\n{text}");
    }
    let eval: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("la3d-demo/eval.json")).unwrap()).unwrap();
    assert!(eval.is_object(), "{eval}");
    // The embedded cameras draw the same world as the file they were derived from.
    let from_file = dir.join("from-file");
    run_ok(
        la3d()
            .args([
                "synth",
                "--images",
                "3",
                "--seed",
                "4",
                "--profile",
                "realistic",
            ])
            .arg("--out")
            .arg(&from_file)
            .arg("--cameras")
            .arg(cameras()),
    );
    for file in ["instances.json", "coco3d_gt.json", "synth_truth.json"] {
        assert_eq!(
            std::fs::read(dir.join("la3d-demo/data").join(file)).unwrap(),
            std::fs::read(from_file.join(file)).unwrap(),
            "{file} differs between the embedded cameras and the camera file"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A database URL's password never reaches an error message.
#[test]
fn a_database_password_is_not_printed() {
    for url in ["mysql://root:hunter2@db/x", "postgresx://root:hunter2@db/x"] {
        let out = la3d()
            .args(["serve", "--listen", "127.0.0.1:0", "--db", url])
            .output()
            .unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !err.contains("hunter2") && err.contains("root:***@"),
            "{err}"
        );
    }
}

/// `la3d probe` (the compose file's healthcheck) succeeds on a ready coordinator and fails
/// on any other answer or none.
#[test]
fn probe_checks_a_coordinators_readiness() {
    use std::io::BufRead;
    let dir = temp_dir("probe");
    let mut serve = la3d_testkit::process::Proc(
        la3d()
            .args(["serve", "--listen", "127.0.0.1:0", "--db"])
            .arg(format!("sqlite://{}", dir.join("store.sqlite").display()))
            .arg("--data-root")
            .arg(&dir)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    let stdout = serve.0.stdout.take().unwrap();
    let line = std::io::BufReader::new(stdout)
        .lines()
        .map_while(Result::ok)
        .find(|l| l.starts_with("listening on "))
        .unwrap();
    let base = line.trim_start_matches("listening on ").to_string();
    let probe = |url: &str| la3d().args(["probe", url]).output().unwrap();
    let ready = probe(&format!("{base}/readyz"));
    let missing = probe(&format!("{base}/nothing-here"));
    serve.kill();
    assert!(
        ready.status.success(),
        "{}",
        String::from_utf8_lossy(&ready.stderr)
    );
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("404"));
    let closed = probe(&format!("{base}/readyz"));
    assert!(!closed.status.success());
    std::fs::remove_dir_all(&dir).ok();
}

/// A cancelled `la3d label` says so and exits non-zero (it printed its boxes and exited
/// 0); run again, it resumes the cancelled run on purpose and finishes it; an output
/// folder that does not exist is named before any work.
#[test]
fn a_cancelled_label_run_fails_then_resumes_and_a_missing_output_folder_is_named() {
    use la3d_store::{Queue, Reports, SqlStore};
    // The cancel must land while the run works. Reaching the store takes the test a
    // moment (connecting, beside a run writing to it); a run that finished first, seen
    // under load, is made again in a fresh folder.
    let mut attempt = 0;
    let (dir, data, label) = loop {
        attempt += 1;
        let dir = temp_dir("label-cancelled");
        let data = dir.join("data");
        synth_into(&data, 80, 8, "clean");
        let out_file = dir.join("labels.json");
        let (data_for_label, out_for_label) = (data.clone(), out_file.clone());
        let label = move || {
            let mut cmd = label_artifacts(&data_for_label, &out_for_label);
            cmd.args(["--workers", "1"]);
            cmd
        };
        let mut first = la3d_testkit::process::Proc(
            label()
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap(),
        );
        // Cancel the run's dataset in its store as soon as it exists, as a cancel during
        // the run does.
        let url = format!("sqlite://{}", dir.join("labels.json.la3d.sqlite").display());
        tokio::runtime::Runtime::new().unwrap().block_on(async {
            let started = std::time::Instant::now();
            loop {
                assert!(
                    started.elapsed() < std::time::Duration::from_secs(60),
                    "no dataset"
                );
                if dir.join("labels.json.la3d.sqlite").exists() {
                    if let Ok(store) = SqlStore::connect(&url).await {
                        if let Some(d) =
                            store.datasets().await.ok().and_then(|d| d.first().cloned())
                        {
                            store.cancel(d.id).await.unwrap();
                            return;
                        }
                    }
                }
                tokio::time::sleep(std::time::Duration::from_millis(10)).await;
            }
        });
        let mut err = String::new();
        std::io::Read::read_to_string(&mut first.0.stderr.take().unwrap(), &mut err).unwrap();
        let status = first.0.wait().unwrap();
        if status.success() && attempt < 3 {
            eprintln!("attempt {attempt}: the run finished before the cancel reached it");
            std::fs::remove_dir_all(&dir).ok();
            continue;
        }
        assert!(!status.success(), "{err}");
        assert!(err.contains("the run was cancelled"), "{err}");
        break (dir, data, label);
    };
    let again = label()
        .arg("--report")
        .arg(dir.join("report.json"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(again.status.success(), "{err}");
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("report.json")).unwrap()).unwrap();
    let coco: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data.join("instances.json")).unwrap()).unwrap();
    // Every annotation has its answer: a box, or a reason.
    assert!(report["boxes"].as_u64().unwrap() > 0, "{report}");
    assert_eq!(
        report["boxes"].as_u64().unwrap() + report["unlabelled"].as_array().unwrap().len() as u64,
        coco["annotations"].as_array().unwrap().len() as u64,
        "{report}"
    );

    let missing = la3d()
        .args(["label", "--coco"])
        .arg(data.join("instances.json"))
        .arg("--out")
        .arg(dir.join("no-such-folder/labels.json"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&missing.stderr);
    assert!(!missing.status.success());
    assert!(
        err.contains("no-such-folder") && err.contains("does not exist"),
        "{err}"
    );
    assert!(!dir.join("no-such-folder").exists());
    std::fs::remove_dir_all(&dir).ok();
}

/// Predictions numbered differently from the truth are counted aloud, not silently scored
/// as misses, and `--match-images coco-image-id` / `--match-categories name` join them.
#[test]
fn eval_names_predictions_that_match_no_image_and_joins_them_on_request() {
    let dir = temp_dir("eval-join");
    let data = dir.join("data");
    synth_into(&data, 4, 9, "clean");
    run_ok(&mut label_artifacts(&data, &dir.join("labels.json")));
    // The truth renumbered as the authors' files are: images from 1,000,000, categories
    // shifted, the COCO image ids kept.
    let mut gt: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data.join("coco3d_gt.json")).unwrap()).unwrap();
    for image in gt["images"].as_array_mut().unwrap() {
        image["id"] = (image["id"].as_u64().unwrap() + 1_000_000).into();
    }
    for c in gt["categories"].as_array_mut().unwrap() {
        c["id"] = (c["id"].as_u64().unwrap() + 500).into();
    }
    for a in gt["annotations"].as_array_mut().unwrap() {
        a["image_id"] = (a["image_id"].as_u64().unwrap() + 1_000_000).into();
        a["category_id"] = (a["category_id"].as_u64().unwrap() + 500).into();
    }
    std::fs::write(dir.join("gt.json"), serde_json::to_vec(&gt).unwrap()).unwrap();
    let eval = |extra: &[&str]| {
        let json = dir.join("eval.json");
        let out = run_ok(
            la3d()
                .arg("eval")
                .arg("--gt")
                .arg(dir.join("gt.json"))
                .arg("--pred")
                .arg(dir.join("labels.json"))
                .arg("--json")
                .arg(&json)
                .args(extra),
        );
        let report: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
        (String::from_utf8_lossy(&out.stderr).into_owned(), report)
    };
    let (warning, report) = eval(&[]);
    let n = report["unmatched_predictions"]["predictions"]
        .as_u64()
        .unwrap();
    assert!(n > 0);
    assert_eq!(report["unmatched_predictions"]["no_image"], n, "{report}");
    assert!(
        warning.contains("--match-images coco-image-id"),
        "{warning}"
    );
    let (warning, report) = eval(&[
        "--match-images",
        "coco-image-id",
        "--match-categories",
        "name",
    ]);
    assert!(!warning.contains("can match nothing"), "{warning}");
    assert_eq!(report["unmatched_predictions"]["no_image"], 0);
    assert_eq!(report["unmatched_predictions"]["no_category"], 0);
    assert!(
        report["summary"]["AP"].as_f64().unwrap() > 50.0,
        "{}",
        report["summary"]
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `la3d label` with an edited input or other settings and the same `--out` used to resume
/// the old run (removed annotations still came out as boxes). The run's record names what
/// changed and the run is refused; the same inputs again resume it.
#[test]
fn a_label_run_of_other_inputs_is_not_resumed_from_the_same_output() {
    let dir = temp_dir("label-fingerprint");
    let data = dir.join("data");
    synth_into(&data, 2, 9, "clean");
    let label = |extra: &[&str]| {
        label_artifacts(&data, &dir.join("labels.json"))
            .args(extra)
            .output()
            .unwrap()
    };
    assert!(label(&[]).status.success());
    let original = std::fs::read(data.join("instances.json")).unwrap();
    let mut coco: serde_json::Value = serde_json::from_slice(&original).unwrap();
    coco["annotations"].as_array_mut().unwrap().pop();
    std::fs::write(
        data.join("instances.json"),
        serde_json::to_vec(&coco).unwrap(),
    )
    .unwrap();
    let edited = label(&[]);
    let err = String::from_utf8_lossy(&edited.stderr);
    assert!(!edited.status.success(), "{err}");
    assert!(
        err.contains("the COCO file's content") && err.contains("another --out"),
        "{err}"
    );
    std::fs::write(data.join("instances.json"), &original).unwrap();
    let other = label(&["--min-area-yaw"]);
    let err = String::from_utf8_lossy(&other.stderr);
    assert!(!other.status.success(), "{err}");
    assert!(err.contains("pipeline setting `min_area_yaw`"), "{err}");
    assert!(!err.contains("COCO file's content"), "{err}");
    let again = label(&[]);
    assert!(
        again.status.success(),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `la3d label --calibrate-scale`: the export (through the coordinator) divides each box
/// by its image's estimated factor, about the camera, and says so; without the flag the
/// boxes keep the depth's scale.
#[test]
fn label_calibrates_the_scale_only_when_asked() {
    let dir = temp_dir("calibrate-scale");
    synth_into(&dir.join("data"), 30, 5, "hard");
    let (plain, calibrated) = (dir.join("plain.json"), dir.join("calibrated.json"));
    run_ok(&mut label_artifacts(&dir.join("data"), &plain));
    run_ok(label_artifacts(&dir.join("data"), &calibrated).arg("--calibrate-scale"));
    let read = |p: &std::path::Path| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
    };
    let (plain, calibrated) = (read(&plain), read(&calibrated));
    let boxes = |f: &serde_json::Value| f["annotations"].as_array().unwrap().clone();
    let (plain, calibrated) = (boxes(&plain), boxes(&calibrated));
    assert_eq!(plain.len(), calibrated.len());
    let mut moved = 0;
    for (p, c) in plain.iter().zip(&calibrated) {
        let scale = &c["diagnostics"]["image_scale"];
        assert_eq!(p["diagnostics"]["image_scale"]["calibrated"], false);
        let factor = scale["factor"].as_f64().unwrap();
        assert_eq!(scale["calibrated"], factor != 1.0, "{scale}");
        for field in ["center_cam", "dimensions"] {
            for (a, b) in p[field]
                .as_array()
                .unwrap()
                .iter()
                .zip(c[field].as_array().unwrap())
            {
                let (a, b) = (a.as_f64().unwrap(), b.as_f64().unwrap());
                assert!(
                    (a / factor - b).abs() <= 1e-9 * a.abs().max(1.0),
                    "{field}: {a} {b}"
                );
            }
        }
        // Scaled about the camera, the box projects where it did.
        assert_eq!(p["bbox2D_proj"], c["bbox2D_proj"]);
        moved += usize::from(factor != 1.0);
    }
    assert!(
        moved > plain.len() / 2,
        "{moved} of {} boxes rescaled",
        plain.len()
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
