//! The remote backend against a real KServe server (PyPI `kserve` 0.21, `ModelServer`),
//! serving every capability from a dataset's artifacts (`scripts/kserve_artifacts.py`):
//! `la3d label` with those remote models gives the boxes the artifacts run gives, with the
//! binary tensor extension and with JSON; the same for box-prompted masks of an
//! Omni3D-style input; the matcher's answer is read as the server wrote it.
//!
//! The server needs a Python with `kserve`: `LA3D_KSERVE_PYTHON`, else the venv
//! `scripts/test` makes at `.cache/venv-kserve`. Without one the test fails saying so,
//! unless `LA3D_SKIP_KSERVE=1`.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use la3d_models::remote::{RemoteConfig, RemoteModel};
use la3d_models::RelativeGeometryModel;
use la3d_testkit::process::{free_port, wait_ready, Proc};
use serde_json::Value;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn kserve_python() -> Option<PathBuf> {
    la3d_testkit::process::test_python(
        "LA3D_KSERVE_PYTHON",
        "venv-kserve",
        "LA3D_SKIP_KSERVE",
        "scripts/test",
    )
}

/// `la3d label` on the dataset's COCO file with its artifacts, and `args` besides.
fn label(dir: &Path, out: &str, models: Option<&Path>) -> Value {
    let artifacts = dir.join("artifacts");
    let coco = dir.join("instances.json");
    label_with(
        dir,
        out,
        models,
        &[
            "--coco".as_ref(),
            coco.as_os_str(),
            "--artifacts".as_ref(),
            artifacts.as_os_str(),
        ],
    )
}

fn label_with(dir: &Path, out: &str, models: Option<&Path>, args: &[&std::ffi::OsStr]) -> Value {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_la3d"));
    cmd.args(["label", "--quiet"]).args(args);
    if !args.iter().any(|a| *a == "--images") {
        cmd.arg("--images").arg(dir.join("images"));
    }
    cmd.arg("--out").arg(dir.join(out));
    if let Some(m) = models {
        cmd.arg("--models").arg(m);
    }
    let run = cmd.output().unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    serde_json::from_slice(&std::fs::read(dir.join(out)).unwrap()).unwrap()
}

fn corners_by_id(labels: &Value) -> Vec<(u64, Vec<f64>)> {
    let mut v: Vec<(u64, Vec<f64>)> = labels["annotations"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| {
            let c: Vec<f64> = a["bbox3D_cam"]
                .as_array()
                .unwrap()
                .iter()
                .flat_map(|p| p.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()))
                .collect();
            (a["id"].as_u64().unwrap(), c)
        })
        .collect();
    v.sort_by_key(|(id, _)| *id);
    v
}

#[test]
fn label_with_models_behind_a_real_kserve_server_gives_the_artifacts_boxes() {
    let Some(python) = kserve_python() else {
        return;
    };
    let dir = la3d_testkit::temp_dir("kserve");
    la3d_testkit::png_dataset(&dir, 3, 5);
    let port = free_port();
    let log = std::fs::File::create(dir.join("server.log")).unwrap();
    let mut server = Proc(
        Command::new(python)
            .arg(repo().join("scripts/kserve_artifacts.py"))
            .arg("--images")
            .arg(dir.join("images"))
            .arg("--artifacts")
            .arg(dir.join("artifacts"))
            .arg("--coco")
            .arg(dir.join("instances.json"))
            .args(["--port", &port.to_string()])
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .unwrap(),
    );
    wait_ready(
        &mut server,
        port,
        "/v2/health/ready",
        Duration::from_secs(120),
        &dir.join("server.log"),
    );
    let reference = corners_by_id(&label(&dir, "artifacts.json", None));
    assert!(reference.len() >= 3, "{reference:?}");
    let section = |name: &str, model: &str, binary: bool| {
        format!(
            "[{name}]\nbackend = \"remote\"\nurl = \"http://127.0.0.1:{port}\"\nmodel = \"{model}\"\nretries = 0\nbinary_data = {binary}\n"
        )
    };
    let depth_sections = |binary| {
        section("relative_geometry", "relative", binary)
            + &section("metric_depth", "metric", binary)
    };
    for binary in [true, false] {
        // Depth from the server, the meshes and matches from the artifacts folder.
        let models = dir.join(format!("models-{binary}.toml"));
        std::fs::write(&models, depth_sections(binary)).unwrap();
        let remote = corners_by_id(&label(
            &dir,
            &format!("remote-{binary}.json"),
            Some(&models),
        ));
        assert_same_boxes(&remote, &reference, &format!("depth, binary {binary}"));
    }

    // Every capability from the server and no artifacts folder at all: super-resolution,
    // amodal completion, elevation and the mesh on each object's crop. Without a matcher the
    // pose comes from the heading search, so the reference runs that way too.
    let coco = dir.join("instances.json");
    let heading_reference = corners_by_id(&label_with(
        &dir,
        "artifacts-headings.json",
        None,
        &[
            "--coco".as_ref(),
            coco.as_os_str(),
            "--artifacts".as_ref(),
            dir.join("artifacts").as_os_str(),
            "--model-free-pose".as_ref(),
        ],
    ));
    assert_eq!(heading_reference.len(), reference.len());
    for binary in [true, false] {
        let models = dir.join(format!("all-{binary}.toml"));
        let all = depth_sections(binary)
            + &section("super_resolution", "super_resolution", binary)
            + &section("amodal_completion", "amodal", binary)
            + &section("elevation", "elevation", binary)
            + &section("image_to_3d", "image_to_3d", binary);
        std::fs::write(&models, all).unwrap();
        let remote = corners_by_id(&label_with(
            &dir,
            &format!("all-{binary}.json"),
            Some(&models),
            &[
                "--coco".as_ref(),
                coco.as_os_str(),
                "--model-free-pose".as_ref(),
            ],
        ));
        assert_same_boxes(
            &remote,
            &heading_reference,
            &format!("every capability, binary {binary}"),
        );
    }

    // An Omni3D-style input: each box's mask from the server's segmentation model (BOOL
    // masks), the file's K; the boxes are the COCO run's.
    let boxes = omni3d_boxes(&dir);
    let models = dir.join("segmentation.toml");
    std::fs::write(&models, section("segmentation", "segmentation", true)).unwrap();
    let remote = corners_by_id(&label_with(
        &dir,
        "omni3d.json",
        Some(&models),
        &[
            "--omni3d".as_ref(),
            boxes.as_os_str(),
            "--artifacts".as_ref(),
            dir.join("artifacts").as_os_str(),
        ],
    ));
    assert_same_boxes(&remote, &reference, "segmentation");

    // The list form of COCO3D's detections (no file names: `<image_id>.png`; Omni3D's
    // category ids) with every capability remote: the heading run's boxes, by the order
    // the list holds them in.
    let (list, original_ids) = detections_list(&dir);
    let mut all = std::fs::read_to_string(dir.join("all-true.toml")).unwrap();
    all += &section("segmentation", "segmentation", true);
    std::fs::write(dir.join("all-segmentation.toml"), all).unwrap();
    let by_list = corners_by_id(&label_with(
        &dir,
        "list.json",
        Some(&dir.join("all-segmentation.toml")),
        &[
            "--omni3d".as_ref(),
            list.as_os_str(),
            "--images".as_ref(),
            dir.join("images-by-id").as_os_str(),
            "--model-free-pose".as_ref(),
        ],
    ));
    // Output ids are COCO3D's start plus the input's (the list's are its order from 1).
    let start = la3d_formats::categories::COCO3D_ANNOTATION_ID_START_VAL;
    let renamed: Vec<(u64, Vec<f64>)> = by_list
        .into_iter()
        .map(|(id, c)| (start + original_ids[(id - start) as usize - 1], c))
        .collect();
    assert_same_boxes(&renamed, &heading_reference, "the list form");

    // The matcher's answer, both ways: the server's fixed 4 x 4 grid of size fractions.
    let query = image::RgbImage::from_pixel(40, 30, image::Rgb([200, 10, 10]));
    let reference_image = image::RgbImage::from_pixel(64, 48, image::Rgb([10, 200, 10]));
    for binary in [true, false] {
        let matcher = remote_model(port, "matcher", binary);
        let matches =
            la3d_models::MatcherModel::matches(&matcher, &query, &reference_image).unwrap();
        assert_eq!(matches.len(), 16, "binary {binary}");
        for (i, m) in matches.iter().enumerate() {
            let (u, v) = ((i % 4) as f64 + 0.5, (i / 4) as f64 + 0.5);
            assert_eq!(
                m.query_px,
                [u * 10.0, v * 7.5],
                "binary {binary}, match {i}"
            );
            assert_eq!(
                m.reference_px,
                [u * 16.0, v * 12.0],
                "binary {binary}, match {i}"
            );
        }
    }

    // What one depth map costs on the wire, both ways (deterministic byte counts).
    let image = image::open(dir.join("images/000001.png"))
        .unwrap()
        .to_rgb8();
    let mut received = Vec::new();
    for binary in [true, false] {
        let model = remote_model(port, "relative", binary);
        let answer = model.relative_geometry(&image).unwrap();
        assert_eq!(answer.depth.width, image.width());
        received.push(
            model
                .traffic
                .response_bytes
                .load(std::sync::atomic::Ordering::Relaxed),
        );
    }
    eprintln!(
        "a {} x {} depth map from KServe: {} bytes binary, {} bytes JSON",
        image.width(),
        image.height(),
        received[0],
        received[1]
    );
    let plane = u64::from(image.width() * image.height()) * 4;
    assert!(received[0] < plane + 4096, "{received:?}");
    assert!(received[1] > 2 * received[0], "{received:?}");
    std::fs::remove_dir_all(&dir).ok();
}

fn remote_model(port: u16, model: &str, binary: bool) -> RemoteModel {
    RemoteModel::new(RemoteConfig {
        url: format!("http://127.0.0.1:{port}"),
        model: model.into(),
        version: None,
        timeout_s: 60.0,
        retries: 0,
        backoff_ms: 10,
        factor: 4,
        binary_data: binary,
        ca_cert: None,
    })
    .unwrap()
}

fn assert_same_boxes(remote: &[(u64, Vec<f64>)], reference: &[(u64, Vec<f64>)], what: &str) {
    assert_eq!(
        remote.iter().map(|r| r.0).collect::<Vec<_>>(),
        reference.iter().map(|r| r.0).collect::<Vec<_>>(),
        "{what}"
    );
    for ((id, ours), (_, theirs)) in remote.iter().zip(reference) {
        // K travels normalised (FP64) and comes back through la3d's conversion: a
        // last-digit change, which the pose solve carries to 5.2e-6 m at worst (measured).
        let worst = ours
            .iter()
            .zip(theirs)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        eprintln!("{what}, annotation {id}: corners within {worst:e} m");
        assert!(
            worst < 1e-5,
            "{what}, annotation {id}: corners off by {worst} m"
        );
    }
}

/// The dataset as an Omni3D-style file: each image's K from its cam_params.json, each
/// annotation's COCO box, no masks.
fn omni3d_boxes(dir: &Path) -> PathBuf {
    let coco: Value =
        serde_json::from_slice(&std::fs::read(dir.join("instances.json")).unwrap()).unwrap();
    let images: Vec<Value> = coco["images"]
        .as_array()
        .unwrap()
        .iter()
        .map(|im| {
            let name = im["file_name"].as_str().unwrap();
            let stem = Path::new(name).file_stem().unwrap().to_string_lossy();
            let cam: Value = serde_json::from_slice(
                &std::fs::read(dir.join("artifacts").join(&*stem).join("cam_params.json")).unwrap(),
            )
            .unwrap();
            serde_json::json!({"id": im["id"], "file_path": name, "width": im["width"],
                "height": im["height"], "K": cam["K"]})
        })
        .collect();
    let annotations: Vec<Value> = coco["annotations"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| {
            serde_json::json!({"id": a["id"], "image_id": a["image_id"],
                "category_id": a["category_id"], "bbox": a["bbox"]})
        })
        .collect();
    let path = dir.join("boxes.json");
    let boxes = serde_json::json!({"images": images, "categories": coco["categories"],
        "annotations": annotations});
    std::fs::write(&path, serde_json::to_vec(&boxes).unwrap()).unwrap();
    path
}

/// The dataset as the list form of `coco3d_val_oracle2d.json`: per image its K, size and
/// boxes with Omni3D category ids, no file names (the images copied to `images-by-id/`
/// as `<image_id>.png`); and the original annotation id of each box in list order.
fn detections_list(dir: &Path) -> (PathBuf, Vec<u64>) {
    let coco: Value =
        serde_json::from_slice(&std::fs::read(dir.join("instances.json")).unwrap()).unwrap();
    let by_id = dir.join("images-by-id");
    std::fs::create_dir_all(&by_id).unwrap();
    let category_name = |id: &Value| {
        coco["categories"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| &c["id"] == id)
            .and_then(|c| c["name"].as_str())
            .unwrap()
            .to_string()
    };
    let mut order = Vec::new();
    let mut list = Vec::new();
    for im in coco["images"].as_array().unwrap() {
        let name = im["file_name"].as_str().unwrap();
        std::fs::copy(
            dir.join("images").join(name),
            by_id.join(format!("{}.png", im["id"])),
        )
        .unwrap();
        let stem = Path::new(name).file_stem().unwrap().to_string_lossy();
        let cam: Value = serde_json::from_slice(
            &std::fs::read(dir.join("artifacts").join(&*stem).join("cam_params.json")).unwrap(),
        )
        .unwrap();
        let mut instances = Vec::new();
        for a in coco["annotations"].as_array().unwrap() {
            if a["image_id"] != im["id"] {
                continue;
            }
            let category =
                la3d_formats::categories::by_name(&category_name(&a["category_id"])).unwrap();
            instances.push(serde_json::json!({"category_id": category.omni3d_id,
                "bbox": a["bbox"], "score": 0.5}));
            order.push(a["id"].as_u64().unwrap());
        }
        list.push(serde_json::json!({"image_id": im["id"], "K": cam["K"],
            "width": im["width"], "height": im["height"], "instances": instances}));
    }
    let path = dir.join("detections.json");
    std::fs::write(&path, serde_json::to_vec(&list).unwrap()).unwrap();
    (path, order)
}
