//! `la3d label --models FILE` end to end on real backends: super-resolution by an ONNX
//! model in ONNX Runtime, every other capability by a server of the Open Inference
//! Protocol started here, the jobs through the embedded coordinator and its workers. The
//! scene is the test kit's cuboid, whose truth the labeler never sees.

use std::process::Command;
use std::sync::Arc;

use la3d_geometry::iou::iou_omni3d;
use la3d_geometry::mesh::mesh_to_glb;
use la3d_geometry::{Point3, Vector3};
use la3d_testkit::cuboid::{colour_matches, coloured_cuboid, cuboid_pose, write_cuboid_scene};
use la3d_testkit::kserve::{
    bytes_output, fp32_output, image_input, input, png_bytes, spawn_kserve, Answer,
};
use serde_json::Value;

const ELEVATION_DEG: f64 = 15.0;

#[test]
fn label_with_a_models_file_runs_every_stage_on_onnx_and_remote_models() {
    let Some(onnx) = la3d_testkit::onnx_setup() else {
        return;
    };
    let dir = la3d_testkit::temp_dir("cli-models");
    let pose = cuboid_pose(30.0, ELEVATION_DEG, Vector3::new(0.3, 0.4, 5.0));
    let (_, scene) = write_cuboid_scene(&dir, &pose);
    let (w, h) = (scene.camera.width, scene.camera.height);
    let k_normalised = [
        [
            scene.camera.fx / f64::from(w),
            0.0,
            (scene.camera.cx + 0.5) / f64::from(w),
        ],
        [
            0.0,
            scene.camera.fy / f64::from(h),
            (scene.camera.cy + 0.5) / f64::from(h),
        ],
        [0.0, 0.0, 1.0],
    ];
    let depth = scene.depth.values_m.clone();
    let fx = scene.camera.fx;
    // A server of perfect models for this scene: depth up to scale and metric, the
    // elevation, the cuboid's mesh in its own frame, a matcher.
    let server = spawn_kserve(Arc::new(move |model: &str, body: &Value| {
        let hw = [h as usize, w as usize];
        match model {
            "moge" => {
                let relative: Vec<f32> = depth.iter().map(|d| d / 3.0).collect();
                let k: Vec<f32> = k_normalised.concat().iter().map(|v| *v as f32).collect();
                Answer::Outputs(vec![
                    fp32_output("depth", &hw, &relative),
                    fp32_output("intrinsics", &[3, 3], &k),
                ])
            }
            "depth_pro" => {
                let focal = input(body, "focal_px")
                    .and_then(|f| f["data"][0].as_f64())
                    .unwrap_or(0.0);
                if (focal - fx).abs() > 1e-2 {
                    return Answer::Status(
                        400,
                        format!("focal_px {focal}, expected the relative model's {fx}"),
                    );
                }
                Answer::Outputs(vec![fp32_output("depth", &hw, &depth)])
            }
            "amodal" => {
                let prompt = input(body, "prompt")
                    .and_then(|p| p["data"][0].as_str())
                    .unwrap_or_default();
                if prompt != "chair" {
                    return Answer::Status(400, format!("prompt {prompt:?}"));
                }
                let crop = image_input(body, "image").to_rgba8();
                let filled = image::RgbaImage::from_fn(crop.width(), crop.height(), |x, y| {
                    let p = crop.get_pixel(x, y);
                    if p.0[3] == 255 {
                        *p
                    } else {
                        image::Rgba([255, 255, 255, 255])
                    }
                });
                Answer::Outputs(vec![bytes_output("image", &png_bytes(&filled.into()))])
            }
            "elevation" => Answer::Outputs(vec![fp32_output(
                "elevation_deg",
                &[1],
                &[ELEVATION_DEG as f32],
            )]),
            "trellis" => {
                let mesh = coloured_cuboid().map_positions(|p| Point3::from(p.coords / 3.0));
                Answer::Outputs(vec![bytes_output("mesh", &mesh_to_glb(&mesh))])
            }
            "mast3r" => {
                let q = image_input(body, "query").to_rgb8();
                let r = image_input(body, "reference").to_rgb8();
                let m = colour_matches(&q, &r);
                let flat: Vec<f32> = m
                    .iter()
                    .flat_map(|m| {
                        [
                            m.query_px[0],
                            m.query_px[1],
                            m.reference_px[0],
                            m.reference_px[1],
                        ]
                    })
                    .map(|v| v as f32)
                    .collect();
                Answer::Outputs(vec![fp32_output("matches", &[m.len(), 4], &flat)])
            }
            other => Answer::Status(404, format!("unknown model {other}")),
        }
    }));
    let url = &server.url;
    let models = format!(
        r#"
        onnxruntime = "{lib}"
        [relative_geometry]
        backend = "remote"
        url = "{url}"
        model = "moge"
        [metric_depth]
        backend = "remote"
        url = "{url}"
        model = "depth_pro"
        [super_resolution]
        backend = "onnx"
        model = "{models}/sr_nearest.onnx"
        input = "lr"
        output = "hr"
        tile = 32
        overlap = 4
        [amodal_completion]
        backend = "remote"
        url = "{url}"
        model = "amodal"
        [elevation]
        backend = "remote"
        url = "{url}"
        model = "elevation"
        [image_to_3d]
        backend = "remote"
        url = "{url}"
        model = "trellis"
        [matcher]
        backend = "remote"
        url = "{url}"
        model = "mast3r"
        "#,
        lib = onnx.library.display(),
        models = onnx.models.display(),
    );
    std::fs::write(dir.join("models.toml"), models).unwrap();
    let out = dir.join("labels.json");
    let run = Command::new(env!("CARGO_BIN_EXE_la3d"))
        .args(["label", "--quiet", "--workers", "2", "--coco"])
        .arg(dir.join("instances.json"))
        .arg("--images")
        .arg(dir.join("images"))
        .arg("--models")
        .arg(dir.join("models.toml"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let labels: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let anns = labels["annotations"].as_array().unwrap();
    assert_eq!(anns.len(), 1, "{labels}");
    let a = &anns[0];
    assert_eq!(a["diagnostics"]["pose"], "matcher", "{a}");
    let corners: [[f64; 3]; 8] = serde_json::from_value(a["bbox3D_cam"].clone()).unwrap();
    let iou = iou_omni3d(
        &la3d_formats::coco3d::corners_of(&corners),
        &scene.truth.corners(),
    );
    eprintln!("3D IoU {iou:.3}; diagnostics {}", a["diagnostics"]);
    assert!(iou > 0.85, "IoU {iou}");
    // The scene stage kept its depth beside the output for the object job.
    assert!(dir
        .join("labels.json.scenes/scene/scene_depth.npy")
        .is_file());
    for (model, calls) in [
        ("moge", 1),
        ("depth_pro", 1),
        ("amodal", 1),
        ("elevation", 1),
        ("trellis", 1),
        ("mast3r", 9),
    ] {
        assert_eq!(server.calls(model), calls, "{model}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// A wrong models file stops `la3d label` before the first job, naming the file, the
/// section, the model and what is wrong; no job store is created.
#[test]
fn label_checks_every_model_before_the_first_job() {
    let Some(onnx) = la3d_testkit::onnx_setup() else {
        return;
    };
    let dir = la3d_testkit::temp_dir("cli-models-bad");
    write_cuboid_scene(&dir, &cuboid_pose(30.0, 15.0, Vector3::new(0.3, 0.4, 5.0)));
    let models = format!(
        "onnxruntime = \"{}\"\n[super_resolution]\nbackend = \"onnx\"\nmodel = \"{}/sr_nearest.onnx\"\ninput = \"lr\"\noutput = \"upscaled\"\ntile = 32\noverlap = 4\n",
        onnx.library.display(),
        onnx.models.display()
    );
    std::fs::write(dir.join("models.toml"), models).unwrap();
    let out = dir.join("labels.json");
    let run = Command::new(env!("CARGO_BIN_EXE_la3d"))
        .args(["label", "--quiet", "--coco"])
        .arg(dir.join("instances.json"))
        .arg("--models")
        .arg(dir.join("models.toml"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!run.status.success());
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(
        err.contains("models.toml")
            && err.contains("[super_resolution]")
            && err.contains("sr_nearest.onnx")
            && err.contains("no output `upscaled`"),
        "{err}"
    );
    assert!(!dir.join("labels.json.la3d.sqlite").exists());
    std::fs::remove_dir_all(&dir).ok();
}

/// A model whose static input size is not the one la3d would feed stops `la3d label` at
/// load, naming the input and both shapes, before any job (it used to fail every object).
#[test]
fn label_refuses_a_static_input_of_another_size_before_the_first_job() {
    let Some(onnx) = la3d_testkit::onnx_setup() else {
        return;
    };
    let dir = la3d_testkit::temp_dir("cli-models-static");
    write_cuboid_scene(&dir, &cuboid_pose(30.0, 15.0, Vector3::new(0.3, 0.4, 5.0)));
    let models = format!(
        "onnxruntime = \"{}\"\n[relative_geometry]\nbackend = \"onnx\"\nmodel = \"{}/depth_static.onnx\"\ninput = \"image\"\noutput = \"depth\"\noutput_kind = \"depth\"\nsize = [32, 24]\n",
        onnx.library.display(),
        onnx.models.display()
    );
    std::fs::write(dir.join("models.toml"), models).unwrap();
    let run = Command::new(env!("CARGO_BIN_EXE_la3d"))
        .args(["label", "--quiet", "--coco"])
        .arg(dir.join("instances.json"))
        .arg("--images")
        .arg(dir.join("images"))
        .arg("--artifacts")
        .arg(dir.join("artifacts"))
        .arg("--models")
        .arg(dir.join("models.toml"))
        .arg("--out")
        .arg(dir.join("labels.json"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success(), "{err}");
    assert!(
        err.contains("[relative_geometry]")
            && err.contains("depth_static.onnx")
            && err.contains("input `image`: the model takes [1, 3, 32, 24]"),
        "{err}"
    );
    assert!(!dir.join("labels.json.la3d.sqlite").exists());
}

/// A run in which every object failed on its models exits non-zero with the models' error,
/// instead of writing zero boxes and succeeding.
#[test]
fn label_fails_when_every_object_failed_on_the_models() {
    let dir = la3d_testkit::temp_dir("cli-models-all-failed");
    write_cuboid_scene(&dir, &cuboid_pose(30.0, 15.0, Vector3::new(0.3, 0.4, 5.0)));
    // A server that has no such model: an answer, not an outage, so nothing is retried.
    let server = spawn_kserve(Arc::new(|model: &str, _: &Value| {
        Answer::Status(404, format!("no model named {model}"))
    }));
    let models = format!(
        "[image_to_3d]\nbackend = \"remote\"\nurl = \"{}\"\nmodel = \"trellis\"\n",
        server.url
    );
    std::fs::write(dir.join("models.toml"), models).unwrap();
    let run = Command::new(env!("CARGO_BIN_EXE_la3d"))
        .args(["label", "--quiet", "--coco"])
        .arg(dir.join("instances.json"))
        .arg("--images")
        .arg(dir.join("images"))
        .arg("--artifacts")
        .arg(dir.join("artifacts"))
        .arg("--models")
        .arg(dir.join("models.toml"))
        .arg("--out")
        .arg(dir.join("labels.json"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success(), "{err}");
    assert!(
        err.contains("every one failed on the models") && err.contains("no model named trellis"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// A stage past `la3d label --job-timeout-seconds` fails as `timed_out`, naming the limit,
/// and a run where every object ended so exits non-zero with that reason.
#[test]
fn label_fails_a_stage_past_its_time_limit() {
    let dir = la3d_testkit::temp_dir("cli-models-time-limit");
    write_cuboid_scene(&dir, &cuboid_pose(30.0, 15.0, Vector3::new(0.3, 0.4, 5.0)));
    // Slower than the limit; what it finally answers does not matter.
    let server = spawn_kserve(Arc::new(|_: &str, _: &Value| {
        Answer::After(
            std::time::Duration::from_millis(1500),
            Box::new(Answer::Status(404, "too late".into())),
        )
    }));
    let models = format!(
        "[image_to_3d]\nbackend = \"remote\"\nurl = \"{}\"\nmodel = \"trellis\"\nretries = 0\n",
        server.url
    );
    std::fs::write(dir.join("models.toml"), models).unwrap();
    let run = Command::new(env!("CARGO_BIN_EXE_la3d"))
        .args(["label", "--quiet", "--job-timeout-seconds", "0.3", "--coco"])
        .arg(dir.join("instances.json"))
        .arg("--images")
        .arg(dir.join("images"))
        .arg("--artifacts")
        .arg(dir.join("artifacts"))
        .arg("--models")
        .arg(dir.join("models.toml"))
        .arg("--out")
        .arg(dir.join("labels.json"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success(), "{err}");
    assert!(
        err.contains("time limit of 0.3 s") && err.contains("--job-timeout-seconds"),
        "{err}"
    );
    assert!(server.calls("trellis") >= 2, "the job was tried again");
    for bad in ["0", "-1", "inf", "NaN", "1e300"] {
        let refused = Command::new(env!("CARGO_BIN_EXE_la3d"))
            .arg("label")
            .arg(format!("--job-timeout-seconds={bad}"))
            .arg("--coco")
            .arg(dir.join("instances.json"))
            .arg("--out")
            .arg(dir.join("never.json"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&refused.stderr);
        assert!(
            !refused.status.success() && err.contains("--job-timeout-seconds must be a positive"),
            "{bad}: {err}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// `la3d bench-models` measures every configured model on real images and the scene stage
/// end to end (here the MoGe-2 and SAM exports of the model fixtures), two calls in flight
/// at once; a model that fails every call (metric depth from a server that is not there)
/// is counted in its row, with the first failure's message, and the run goes on.
#[test]
fn bench_models_prints_each_models_latency_and_counts_failures() {
    let Some(onnx) = la3d_testkit::onnx_setup() else {
        return;
    };
    let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../crates/models/tests/fixtures/real");
    let dir = la3d_testkit::temp_dir("bench-models");
    std::fs::create_dir_all(dir.join("images")).unwrap();
    for i in 0..2 {
        let name = format!("image_{i}.png");
        std::fs::copy(fixtures.join(&name), dir.join("images").join(&name)).unwrap();
    }
    // A port nothing listens on: bound, then let go.
    let gone = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let text = format!(
        "onnxruntime = \"{}\"\n[relative_geometry]\nbackend = \"onnx\"\npreset = \"moge-2\"\nmodel = \"{}\"\n\
         constants = {{ num_tokens = 300 }}\n[metric_depth]\nbackend = \"remote\"\nurl = \"http://127.0.0.1:{gone}\"\n\
         model = \"depth\"\nretries = 0\n[segmentation]\nbackend = \"onnx\"\nencoder = \"{}\"\ndecoder = \"{}\"\n",
        onnx.library.display(),
        fixtures.join("moge2.onnx").display(),
        fixtures.join("sam_encoder.onnx").display(),
        fixtures.join("sam_decoder.onnx").display()
    );
    std::fs::write(dir.join("models.toml"), text).unwrap();
    let run = Command::new(env!("CARGO_BIN_EXE_la3d"))
        .args([
            "bench-models",
            "--repeat",
            "2",
            "--concurrency",
            "2",
            "--models",
        ])
        .arg(dir.join("models.toml"))
        .arg("--images")
        .arg(dir.join("images"))
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{}\n{out}",
        String::from_utf8_lossy(&run.stderr)
    );
    for (row, calls, errors) in [
        ("relative_geometry", 4, 0),
        ("metric_depth", 4, 4),
        ("segmentation (1 box)", 4, 0),
        ("super_resolution (128 px crop)", 4, 0),
        ("scene stage", 2, 2),
    ] {
        let line = out
            .lines()
            .find(|l| l.starts_with(row))
            .unwrap_or_else(|| panic!("no {row} row in:\n{out}"));
        let fields: Vec<&str> = line[row.len()..].split_whitespace().collect();
        assert_eq!(fields[0], calls.to_string(), "{line}");
        assert_eq!(fields[1], errors.to_string(), "{line}");
        if errors < calls {
            let p50: f64 = fields[2].parse().unwrap();
            assert!(p50 > 0.0, "{line}");
        }
    }
    let failed = out
        .lines()
        .find(|l| l.starts_with("metric_depth: 4 failed; the first: "))
        .unwrap_or_else(|| panic!("no failure line in:\n{out}"));
    assert!(failed.contains(&format!("127.0.0.1:{gone}")), "{failed}");
    std::fs::remove_dir_all(&dir).ok();
}

/// An Omni3D-style input (images with K and 2D boxes, no masks) through `la3d label
/// --omni3d`: each box's mask comes from the SAM export of the model fixtures (checked
/// against SamPredictor in crates/models), the file's K wins over the artifacts' camera,
/// and every annotation ends with a box or a reason.
#[test]
fn label_an_omni3d_style_box_file_with_sam_masks_and_the_files_k() {
    let Some(onnx) = la3d_testkit::onnx_setup() else {
        return;
    };
    let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../crates/models/tests/fixtures/real");
    let dir = la3d_testkit::temp_dir("omni3d-input");
    let data = dir.join("data");
    la3d_testkit::synth_into(&data, 2, 6, la3d_synth::Profile::Clean);
    let coco: Value =
        serde_json::from_slice(&std::fs::read(data.join("instances.json")).unwrap()).unwrap();
    // K 2 % longer in focal than the artifacts' cam_params.json: which one is used shows.
    let mut images = Vec::new();
    for im in coco["images"].as_array().unwrap() {
        let stem = std::path::Path::new(im["file_name"].as_str().unwrap())
            .file_stem()
            .unwrap()
            .to_string_lossy()
            .into_owned();
        let cam: Value = serde_json::from_slice(
            &std::fs::read(data.join("artifacts").join(&stem).join("cam_params.json")).unwrap(),
        )
        .unwrap();
        let mut k: [[f64; 3]; 3] = serde_json::from_value(cam["K"].clone()).unwrap();
        k[0][0] *= 1.02;
        k[1][1] *= 1.02;
        images.push(
            serde_json::json!({"id": im["id"], "file_path": im["file_name"],
            "width": im["width"], "height": im["height"], "K": k}),
        );
    }
    let annotations: Vec<Value> = coco["annotations"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| {
            let b: Vec<f64> = serde_json::from_value(a["bbox"].clone()).unwrap();
            serde_json::json!({"id": a["id"], "image_id": a["image_id"], "category_id": a["category_id"],
                "bbox2D_tight": [b[0], b[1], b[0] + b[2], b[1] + b[3]]})
        })
        .collect();
    let boxes = serde_json::json!({"images": images, "categories": coco["categories"], "annotations": annotations});
    std::fs::write(dir.join("boxes.json"), serde_json::to_vec(&boxes).unwrap()).unwrap();
    let models = format!(
        "onnxruntime = \"{}\"\n[segmentation]\nbackend = \"onnx\"\nencoder = \"{}\"\ndecoder = \"{}\"\n",
        onnx.library.display(),
        fixtures.join("sam_encoder.onnx").display(),
        fixtures.join("sam_decoder.onnx").display()
    );
    std::fs::write(dir.join("sam.toml"), &models).unwrap();
    let out = dir.join("labels.json");
    let run = Command::new(env!("CARGO_BIN_EXE_la3d"))
        .args(["label", "--quiet", "--omni3d"])
        .arg(dir.join("boxes.json"))
        .arg("--images")
        .arg(data.join("images"))
        .arg("--artifacts")
        .arg(data.join("artifacts"))
        .arg("--models")
        .arg(dir.join("sam.toml"))
        .arg("--out")
        .arg(&out)
        .arg("--report")
        .arg(dir.join("report.json"))
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let labels: Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    for (written, given) in labels["images"].as_array().unwrap().iter().zip(&images) {
        assert_eq!(written["K"], given["K"], "the file's K wins");
    }
    let report: Value =
        serde_json::from_slice(&std::fs::read(dir.join("report.json")).unwrap()).unwrap();
    assert_eq!(
        report["boxes"].as_u64().unwrap() + report["unlabelled"].as_array().unwrap().len() as u64,
        annotations.len() as u64,
        "{report}"
    );
    // The masks labelled are SAM's for those boxes, bit for bit.
    let derived = dir.join("labels.json.coco.json");
    let parsed =
        la3d_formats::coco::parse_instances("derived", &std::fs::read(&derived).unwrap()).unwrap();
    assert_eq!(parsed.annotations.len(), annotations.len());
    let sam = la3d_models::Models::load(&la3d_models::ModelsConfig::parse(&models).unwrap())
        .unwrap()
        .segmentation
        .unwrap();
    let first = &parsed.images[0];
    let pixels = image::open(data.join("images").join(&first.file_name))
        .unwrap()
        .to_rgb8();
    let mine: Vec<&la3d_formats::coco::Annotation> = parsed
        .annotations
        .iter()
        .filter(|a| a.image_id == first.id)
        .collect();
    let prompts: Vec<[f64; 4]> = mine
        .iter()
        .map(|a| {
            let given = annotations.iter().find(|g| g["id"] == a.id).unwrap();
            serde_json::from_value(given["bbox2D_tight"].clone()).unwrap()
        })
        .collect();
    let direct = sam.segment_boxes(&pixels, &prompts).unwrap();
    for (a, m) in mine.iter().zip(direct) {
        let decoded = la3d_formats::mask::decode_segmentation(
            a.segmentation.as_ref().unwrap(),
            first.height,
            first.width,
        )
        .unwrap()
        .to_mask();
        let want = la3d_formats::mask::Mask::new(m.height, m.width, m.inside).unwrap();
        assert!(decoded == want, "annotation {}", a.id);
    }
    std::fs::remove_dir_all(&dir).ok();
}
