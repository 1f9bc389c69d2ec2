//! `la3d label` against la3d's own model servers (`deploy/models`, `python -m la3d_models`):
//! MoGe-2 built with random weights in its real architecture (the checkpoint written by
//! `deploy/models/tests/tiny.py`, loaded by MoGe's own `from_pretrained` as a user's
//! weights are) serves relative geometry and metric depth; the other stages come from the
//! dataset's artifacts. Boxes from random weights mean nothing (here their point maps give
//! negative focal lengths and depth the alignment cannot use, which la3d refuses and
//! records), so what is checked is the flow: every object gets a box or a reason, every
//! box is finite and in front of the camera, every answer is read as a tensor of the
//! image's shape, the depth came from the server (its log has the calls), and a model that
//! answers NaN becomes each affected object's recorded error, not a crash.
//!
//! The servers need the Python of `scripts/setup-models` (`LA3D_MODELS_PYTHON`, else
//! `.cache/venv-models`); without it the test fails saying so, unless
//! `LA3D_SKIP_MODEL_SERVERS=1`.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use la3d_testkit::process::{free_port, wait_ready, Proc};
use serde_json::Value;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn models_python() -> Option<PathBuf> {
    la3d_testkit::process::test_python(
        "LA3D_MODELS_PYTHON",
        "venv-models",
        "LA3D_SKIP_MODEL_SERVERS",
        "scripts/setup-models",
    )
}

/// `tiny.write_checkpoint`: MoGe's real architecture, random weights (seeded).
fn checkpoint(python: &Path, path: &Path, seed: u64, poison: bool) {
    let script = format!(
        "import sys; sys.path.insert(0, {tests:?}); import tiny; \
         tiny.write_checkpoint('moge-2', {path:?}, {seed}, poison={poison})",
        tests = repo().join("deploy/models/tests").display().to_string(),
        path = path.display().to_string(),
        poison = if poison { "True" } else { "False" },
    );
    run_python(python, &script);
}

/// Runs Python code with the models' interpreter; a failure shows its stderr.
fn run_python(python: &Path, script: &str) {
    let done = Command::new(python).args(["-c", script]).output().unwrap();
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
}

/// `python -m la3d_models` on `dir/servers.toml` at `port`, once it answers ready; its
/// output in `dir/server.log` and `dir/server.err`.
fn start_servers(python: &Path, dir: &Path, port: u16, ready_within: Duration) -> Proc {
    let mut server = Proc(
        Command::new(python)
            .args(["-m", "la3d_models", "--config"])
            .arg(dir.join("servers.toml"))
            .args(["--http-port", &port.to_string()])
            .current_dir(repo().join("deploy/models"))
            .stdout(std::fs::File::create(dir.join("server.log")).unwrap())
            .stderr(Stdio::from(
                std::fs::File::create(dir.join("server.err")).unwrap(),
            ))
            .spawn()
            .unwrap(),
    );
    wait_ready(
        &mut server,
        port,
        "/v2/health/ready",
        ready_within,
        &dir.join("server.err"),
    );
    server
}

/// One served model: its name, architecture, capability, weights (a file or folder under
/// the weights folder) and options (TOML lines).
type Served<'a> = (&'a str, &'a str, &'a str, &'a str, &'a str);

/// Servers for `served` (their weights under `weights`) and la3d's models file naming
/// each as its capability's remote model: the running servers and that file.
fn serve(python: &Path, dir: &Path, weights: &Path, served: &[Served]) -> (Proc, PathBuf) {
    let port = free_port();
    let mut servers = String::new();
    let mut models = String::new();
    for (name, architecture, capability, file, options) in served {
        servers += &format!(
            "[[models]]\nname = \"{name}\"\narchitecture = \"{architecture}\"\ncapability = \
             \"{capability}\"\nweights = {:?}\n[models.options]\n{options}\n\n",
            weights.join(file).display().to_string()
        );
        models += &format!(
            "[{capability}]\nbackend = \"remote\"\nurl = \"http://127.0.0.1:{port}\"\nmodel = \
             \"{name}\"\nretries = 0\ntimeout_s = 600\nbinary_data = true\n\n"
        );
    }
    std::fs::write(dir.join("servers.toml"), servers).unwrap();
    let file = dir.join("models.toml");
    std::fs::write(&file, models).unwrap();
    let server = start_servers(python, dir, port, Duration::from_secs(300));
    (server, file)
}

fn label(dir: &Path, out: &str, models: &Path) -> (std::process::Output, Option<Value>) {
    let run = Command::new(env!("CARGO_BIN_EXE_la3d"))
        .args(["label", "--quiet", "--coco"])
        .arg(dir.join("instances.json"))
        .arg("--images")
        .arg(dir.join("images"))
        .arg("--artifacts")
        .arg(dir.join("artifacts"))
        .arg("--models")
        .arg(models)
        .arg("--report")
        .arg(dir.join(format!("{out}.report.json")))
        .arg("--out")
        .arg(dir.join(out))
        .output()
        .unwrap();
    let report = std::fs::read(dir.join(format!("{out}.report.json")))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok());
    (run, report)
}

/// `la3d label` with `models`: it succeeds, every object has a box or a reason, every box
/// is finite and in front of the camera. The number of boxes, and each reason (its code,
/// or its message when the job failed).
fn label_and_account(dir: &Path, out: &str, models: &Path, objects: usize) -> (usize, Vec<String>) {
    let (run, report) = label(dir, out, models);
    let err = String::from_utf8_lossy(&run.stderr);
    // A run where every selected object failed on its models exits non-zero and says so;
    // anything else is a success.
    assert!(
        run.status.success() || err.contains("every one failed on the models"),
        "{out}: {err}"
    );
    let report = report.unwrap();
    let labels: Value = serde_json::from_slice(&std::fs::read(dir.join(out)).unwrap()).unwrap();
    let boxes = labels["annotations"].as_array().unwrap();
    let unlabelled = report["unlabelled"].as_array().unwrap();
    assert_eq!(
        boxes.len() + unlabelled.len(),
        objects,
        "{out}: a box or a reason for every object: {report}"
    );
    assert_eq!(run.status.success(), !boxes.is_empty(), "{out}: {err}");
    for a in boxes {
        let centre: Vec<f64> = serde_json::from_value(a["center_cam"].clone()).unwrap();
        let dims: Vec<f64> = serde_json::from_value(a["dimensions"].clone()).unwrap();
        assert!(
            centre.iter().chain(&dims).all(|v| v.is_finite()) && centre[2] > 0.0,
            "{out}: {a}"
        );
    }
    let reasons = unlabelled
        .iter()
        .map(|u| {
            u["detail"]["message"]
                .as_str()
                .or(u["code"].as_str())
                .unwrap_or_default()
                .to_string()
        })
        .collect();
    (boxes.len(), reasons)
}

#[test]
fn label_runs_on_moge_served_by_la3ds_model_server() {
    let Some(python) = models_python() else {
        return;
    };
    let dir = la3d_testkit::temp_dir("model-servers");
    la3d_testkit::png_dataset(&dir, 3, 5);
    let (good, poisoned) = (dir.join("moge2.pt"), dir.join("poisoned.pt"));
    checkpoint(&python, &good, 12, false);
    checkpoint(&python, &poisoned, 13, true);
    let port = free_port();
    let mut config = String::new();
    for (name, capability, weights) in [
        ("relative", "relative_geometry", &good),
        ("metric", "metric_depth", &good),
        ("poisoned", "relative_geometry", &poisoned),
    ] {
        config += &format!(
            "[[models]]\nname = \"{name}\"\narchitecture = \"moge-2\"\ncapability = \
             \"{capability}\"\nweights = {:?}\n[models.options]\nnum_tokens = 300\n\n",
            weights.display().to_string()
        );
    }
    std::fs::write(dir.join("servers.toml"), config).unwrap();
    let log = dir.join("server.log");
    let mut server = start_servers(&python, &dir, port, Duration::from_secs(180));
    let section = |capability: &str, model: &str, binary: bool| {
        format!(
            "[{capability}]\nbackend = \"remote\"\nurl = \"http://127.0.0.1:{port}\"\nmodel = \
             \"{model}\"\nretries = 0\nbinary_data = {binary}\n"
        )
    };
    let coco: Value =
        serde_json::from_slice(&std::fs::read(dir.join("instances.json")).unwrap()).unwrap();
    let objects = coco["annotations"].as_array().unwrap().len();
    // Metric depth from the server, the rest from the artifacts: boxes come out.
    let mut reasons = Vec::new();
    for binary in [true, false] {
        let models = dir.join(format!("models-{binary}.toml"));
        std::fs::write(&models, section("metric_depth", "metric", binary)).unwrap();
        let (boxes, why) =
            label_and_account(&dir, &format!("labels-{binary}.json"), &models, objects);
        println!("metric depth served, binary {binary}: {boxes} boxes, reasons {why:?}");
        reasons.extend(why);
    }
    // Relative geometry from the server too. Random weights may give a point map whose
    // focal comes out negative: la3d then refuses the answer and says so for each object
    // of that image, which is what is checked here (the flow, not the quality).
    let models = dir.join("models-both.toml");
    std::fs::write(
        &models,
        section("relative_geometry", "relative", true) + &section("metric_depth", "metric", true),
    )
    .unwrap();
    let (boxes, why) = label_and_account(&dir, "labels-both.json", &models, objects);
    println!("relative geometry and metric depth served: {boxes} boxes, reasons {why:?}");
    reasons.extend(why);
    // Every answer was read as a tensor of the image's shape (a decoding failure names the
    // output): what stops an object is la3d's own check of what random weights make.
    for reason in &reasons {
        assert!(
            !reason.contains("output `"),
            "an answer la3d could not read: {reason}"
        );
    }
    // `la3d bench-models` against the server, three calls in flight (the server batches
    // them): every call of both models answered; the scene stage timed, its refusals of
    // random weights counted rather than ending the run.
    let bench = Command::new(env!("CARGO_BIN_EXE_la3d"))
        .args([
            "bench-models",
            "--repeat",
            "2",
            "--concurrency",
            "3",
            "--models",
        ])
        .arg(&models)
        .arg("--images")
        .arg(dir.join("images"))
        .output()
        .unwrap();
    let table = String::from_utf8_lossy(&bench.stdout);
    println!("{table}");
    assert!(
        bench.status.success(),
        "{}",
        String::from_utf8_lossy(&bench.stderr)
    );
    for (row, calls) in [
        ("relative_geometry", 6),
        ("metric_depth", 6),
        ("scene stage", 3),
    ] {
        let line = table
            .lines()
            .find(|l| l.starts_with(row))
            .unwrap_or_else(|| panic!("no {row} row in:\n{table}"));
        let fields: Vec<&str> = line[row.len()..].split_whitespace().collect();
        assert_eq!(fields[0], calls.to_string(), "{line}");
        if row != "scene stage" {
            assert_eq!(fields[1], "0", "{line}");
        }
    }
    let calls = std::fs::read_to_string(&log).unwrap_or_default()
        + &std::fs::read_to_string(dir.join("server.err")).unwrap_or_default();
    for model in ["relative", "metric"] {
        assert!(
            calls.contains(&format!("/v2/models/{model}/infer")),
            "the server was asked for {model}: {calls}"
        );
    }

    // A model that answers NaN: the server names it, la3d records it with every object of
    // the images it could not see.
    let models = dir.join("models-poisoned.toml");
    std::fs::write(
        &models,
        section("relative_geometry", "poisoned", true) + &section("metric_depth", "metric", true),
    )
    .unwrap();
    let (run, report) = label(&dir, "labels-poisoned.json", &models);
    let err = String::from_utf8_lossy(&run.stderr);
    let report = report.unwrap_or_default();
    // Every selected object failed on its models: the run says so and exits non-zero
    // (before, a run whose scenes all died on their models exited 0).
    assert!(!run.status.success(), "{err}");
    assert!(
        err.contains("every one failed on the models") && err.contains("model_error: poisoned"),
        "the server's named error reaches the user: {err}"
    );
    assert!(
        report.to_string().contains("model_error: poisoned"),
        "{report}"
    );
    server.terminate();
}

/// Every stage an object goes through after its scene, served by la3d's model servers at
/// once: super-resolution (the x4 diffusion upscaler), amodal completion
/// (InstructPix2Pix), image to 3D (Shap-E) and the matcher (LoFTR), all random weights in
/// their real architectures. The scene comes from the artifacts: random MoGe answers give
/// focal lengths or depth la3d refuses, which would end every object at its scene before
/// these stages (the first test serves the scene). Each server was asked, every object has
/// a box or a reason, and no answer was unreadable.
#[test]
fn label_runs_with_every_object_stage_on_la3ds_model_servers() {
    let Some(python) = models_python() else {
        return;
    };
    let dir = la3d_testkit::temp_dir("model-servers-all");
    la3d_testkit::png_dataset(&dir, 2, 8);
    // One object: it takes 16 matcher calls, a mesh and two diffusion runs, about a minute
    // on CPU (`.ci/run` has to stay under 45 minutes cold).
    let path = dir.join("instances.json");
    let mut coco: Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    coco["annotations"].as_array_mut().unwrap().truncate(1);
    let objects = coco["annotations"].as_array().unwrap().len();
    std::fs::write(&path, serde_json::to_vec(&coco).unwrap()).unwrap();
    let weights = dir.join("weights");
    let script = format!(
        "import sys; sys.path.insert(0, {tests:?}); import tiny; tiny.write_every_stage({w:?}, 51)",
        tests = repo().join("deploy/models/tests").display().to_string(),
        w = weights.display().to_string(),
    );
    run_python(&python, &script);
    println!("weights seeded 51 to 55 in {}", weights.display());

    let served = [
        (
            "upscale",
            "sd-x4-upscaler",
            "super_resolution",
            "upscaler",
            "num_inference_steps = 2",
        ),
        (
            "amodal",
            "instruct-pix2pix",
            "amodal_completion",
            "ip2p",
            "num_inference_steps = 2",
        ),
        (
            "mesh",
            "shap-e",
            "image_to_3d",
            "shap-e",
            "num_inference_steps = 2\nframe_size = 32",
        ),
        (
            "matcher",
            "loftr",
            "matcher",
            "loftr.ckpt",
            "threshold = 0.0\nmax_side = 128",
        ),
    ];
    let (mut server, models) = serve(&python, &dir, &weights, &served);
    let (boxes, reasons) = label_and_account(&dir, "labels.json", &models, objects);
    println!("every object stage served: {boxes} boxes, reasons {reasons:?}");
    for reason in &reasons {
        assert!(
            !reason.contains("output `"),
            "an answer la3d could not read: {reason}"
        );
    }
    let calls = std::fs::read_to_string(dir.join("server.log")).unwrap_or_default()
        + &std::fs::read_to_string(dir.join("server.err")).unwrap_or_default();
    for (name, ..) in served {
        assert!(
            calls.contains(&format!("/v2/models/{name}/infer")),
            "the server was asked for {name}: {reasons:?}"
        );
    }
    server.terminate();
}

/// Photos with no annotations at all, only category names: `la3d label --photos DIR
/// --categories ...` finds the objects with OWLv2, segments them with SAM (both la3d's
/// servers, random weights in the real architectures) and labels the COCO file it made,
/// the scene from MoGe-2. The photo is real (a COCO val image; SAM's ViT-B takes about 17 s
/// a photo on CPU). What is checked is the flow: the COCO file beside the labels holds the
/// photo and, for each detection,
/// a mask of the photo's size in one of the categories asked for; every object then has a
/// box or a reason.
#[test]
fn label_photos_with_only_category_names() {
    let Some(python) = models_python() else {
        return;
    };
    let dir = la3d_testkit::temp_dir("model-servers-photos");
    let photos = dir.join("photos");
    std::fs::create_dir_all(&photos).unwrap();
    let name = "000000044260.jpg";
    std::fs::copy(
        la3d_testkit::test_data().join("coco_examples").join(name),
        photos.join(name),
    )
    .unwrap();
    let weights = dir.join("weights");
    let script = format!(
        "import sys; sys.path.insert(0, {tests:?}); import tiny, os; os.makedirs({w:?}); \
         tiny.write_owlv2(os.path.join({w:?}, 'owlv2'), 71); \
         tiny.write_sam_checkpoint(os.path.join({w:?}, 'sam.pth'), 72); \
         tiny.write_checkpoint('moge-2', os.path.join({w:?}, 'moge2.pt'), 73)",
        tests = repo().join("deploy/models/tests").display().to_string(),
        w = weights.display().to_string(),
    );
    run_python(&python, &script);
    println!("OWLv2 seeded 71, SAM 72, MoGe-2 73");
    let served = [
        (
            "detect",
            "owlv2",
            "detection",
            "owlv2",
            "threshold = 0.0\nmax_detections = 2",
        ),
        ("sam", "sam-vit-b", "segmentation", "sam.pth", ""),
        (
            "relative",
            "moge-2",
            "relative_geometry",
            "moge2.pt",
            "num_tokens = 300",
        ),
        (
            "metric",
            "moge-2",
            "metric_depth",
            "moge2.pt",
            "num_tokens = 300",
        ),
    ];
    let (mut server, models) = serve(&python, &dir, &weights, &served);
    let out = dir.join("labels.json");
    let run = Command::new(env!("CARGO_BIN_EXE_la3d"))
        .args(["label", "--quiet", "--photos"])
        .arg(&photos)
        .args(["--categories", "chair, person,dining table"])
        .arg("--models")
        .arg(&models)
        .arg("--report")
        .arg(dir.join("report.json"))
        .arg("--keep-truncated")
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(
        run.status.success() || err.contains("every one failed on the models"),
        "{err}"
    );
    let coco: Value =
        serde_json::from_slice(&std::fs::read(dir.join("labels.json.coco.json")).unwrap()).unwrap();
    let images = coco["images"].as_array().unwrap();
    assert_eq!(images.len(), 1, "{coco}");
    let annotations = coco["annotations"].as_array().unwrap();
    assert!(
        !annotations.is_empty() && annotations.len() <= 2,
        "up to two detections a photo: {}",
        annotations.len()
    );
    for a in annotations {
        assert!(
            [62, 1, 67].contains(&a["category_id"].as_u64().unwrap()),
            "{a}"
        );
        let image = images.iter().find(|i| i["id"] == a["image_id"]).unwrap();
        assert_eq!(
            a["segmentation"]["size"],
            serde_json::json!([image["height"], image["width"]]),
            "{a}"
        );
    }
    assert!(
        images.iter().all(|i| i.get("K").is_none()),
        "no K was known"
    );
    let report: Value =
        serde_json::from_slice(&std::fs::read(dir.join("report.json")).unwrap()).unwrap();
    let labels: Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    let boxes = labels["annotations"].as_array().unwrap().len();
    let unlabelled = report["unlabelled"].as_array().unwrap().len();
    println!(
        "photos: {} objects found, {boxes} boxes, {unlabelled} without",
        annotations.len()
    );
    assert_eq!(boxes + unlabelled, annotations.len(), "{report}");
    server.terminate();
}
