//! The object stages on model backends: super-resolved crop, amodal completion, elevation,
//! image to 3D, and the matcher's two passes, on a scene whose truth is built here (a
//! cuboid at a known pose, drawn by the rasteriser), never by the labeler's own fit.
//!
//! The models are test doubles of the capability traits: the image-to-3D model hands back
//! the cuboid in its own frame at another scale; the matcher pairs pixels of equal colour
//! (`la3d_testkit::cuboid`).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};

use la3d_geometry::iou::iou_omni3d;
use la3d_geometry::Vector3;
use la3d_models::{AmodalCompletionModel, ModelError, Models, RgbImage, RgbaImage};
use la3d_pipeline::jobs::{run_scene, ObjectOutcome, Sources};
use la3d_pipeline::PipelineConfig;
use la3d_testkit::cuboid::{
    cuboid_pose, label_cuboid, write_cuboid_scene, ColourMatcher, CuboidMesh, FixedElevation,
};

const ELEVATION_DEG: f64 = 15.0;

struct RecordingAmodal {
    prompts: Mutex<Vec<String>>,
}
impl AmodalCompletionModel for RecordingAmodal {
    fn complete(&self, crop: &RgbaImage, prompt: &str) -> Result<RgbaImage, ModelError> {
        self.prompts.lock().unwrap().push(prompt.to_string());
        // Paints the hidden part white; the stage must paste the visible pixels back.
        Ok(RgbaImage::from_pixel(
            crop.width(),
            crop.height(),
            image::Rgba([255, 255, 255, 255]),
        ))
    }
}

#[test]
fn the_matcher_path_recovers_a_known_cuboid_through_every_model_stage() {
    let dir = la3d_testkit::temp_dir("models-matcher");
    let seed = 0;
    eprintln!("seed {seed} (fixed poses below)");
    for (yaw, center) in [
        (30.0, Vector3::new(0.3, 0.4, 5.0)),
        (200.0, Vector3::new(-0.8, 0.2, 7.0)),
    ] {
        let pose = cuboid_pose(yaw, ELEVATION_DEG, center);
        let (coco, truth) = write_cuboid_scene(&dir, &pose);
        let image_to_3d = Arc::new(CuboidMesh::new(1.0 / 3.0, Vector3::new(0.2, -0.1, 0.05)));
        let amodal = Arc::new(RecordingAmodal {
            prompts: Mutex::new(Vec::new()),
        });
        let matcher = Arc::new(ColourMatcher::default());
        let sources = Sources {
            artifacts: Some(dir.join("artifacts")),
            images: Some(dir.join("images")),
            scene_cache: None,
            models: Models {
                amodal_completion: amodal.clone(),
                elevation: Some(Arc::new(FixedElevation(ELEVATION_DEG))),
                image_to_3d: Some(image_to_3d.clone()),
                matcher: Some(matcher.clone()),
                ..Models::default()
            },
        };
        let config = PipelineConfig {
            seed,
            ..Default::default()
        };
        let outcome = label_cuboid(&sources, &coco, &config);
        let ObjectOutcome::Labelled { annotation } = outcome else {
            panic!("yaw {yaw}: {outcome:?}")
        };
        let d = annotation.diagnostics.clone().unwrap();
        assert_eq!(d["pose"], "matcher", "{d}");
        assert_eq!(
            matcher.calls.load(Ordering::SeqCst),
            9,
            "8 azimuths and one re-render"
        );
        assert_eq!(*amodal.prompts.lock().unwrap(), vec!["chair".to_string()]);
        // The crop the mesh model saw: 512 x 512, the object's longer side 70 % of it, and
        // the visible pixels pasted back over the amodal model's white.
        let crops = image_to_3d.crops.lock().unwrap();
        let crop = &crops[0];
        assert_eq!(crop.dimensions(), (512, 512));
        let xs: Vec<u32> = crop
            .enumerate_pixels()
            .filter(|(_, _, p)| p.0 != [255, 255, 255, 255])
            .map(|(x, _, _)| x)
            .collect();
        let ys: Vec<u32> = crop
            .enumerate_pixels()
            .filter(|(_, _, p)| p.0 != [255, 255, 255, 255])
            .map(|(_, y, _)| y)
            .collect();
        let longer = (xs.iter().max().unwrap() - xs.iter().min().unwrap())
            .max(ys.iter().max().unwrap() - ys.iter().min().unwrap())
            + 1;
        assert!(
            (f64::from(longer) / 512.0 - 0.7).abs() < 0.03,
            "fill {}",
            f64::from(longer) / 512.0
        );

        let got = la3d_formats::coco3d::corners_of(&annotation.bbox3D_cam);
        let iou = iou_omni3d(&got, &truth.truth.corners());
        eprintln!("yaw {yaw}: 3D IoU {iou:.3}, diagnostics {d}");
        assert!(iou > 0.85, "yaw {yaw}: IoU {iou}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

fn formula(p: &image::Rgb<u8>) -> f32 {
    0.5 + 2.0 * f32::from(p.0[0]) / 255.0 + f32::from(p.0[1]) / 255.0
}

/// A metric-depth server: `formula(pixel) * focal / 100`, or 503 for the model `down`.
fn metric_server() -> la3d_testkit::kserve::KserveServer {
    use la3d_testkit::kserve::{fp32_output, image_input, input, spawn_kserve, Answer};
    spawn_kserve(Arc::new(|model: &str, body: &serde_json::Value| {
        if model == "down" {
            return Answer::Status(503, "overloaded".into());
        }
        let img = image_input(body, "image").to_rgb8();
        let focal = input(body, "focal_px")
            .and_then(|f| f["data"][0].as_f64())
            .unwrap_or(0.0) as f32;
        let depth: Vec<f32> = img.pixels().map(|p| formula(p) * focal / 100.0).collect();
        Answer::Outputs(vec![fp32_output(
            "depth",
            &[img.height() as usize, img.width() as usize],
            &depth,
        )])
    }))
}

#[test]
fn the_scene_stage_runs_onnx_relative_geometry_and_remote_metric_depth_and_keeps_the_result() {
    let Some(onnx) = la3d_testkit::onnx_setup() else {
        return;
    };
    let server = metric_server();
    let dir = la3d_testkit::temp_dir("models-scene");
    let (w, h) = (64u32, 48u32);
    let img = RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 4) as u8, (y * 5) as u8, 3]));
    std::fs::create_dir_all(dir.join("images")).unwrap();
    img.save(dir.join("images/a.png")).unwrap();
    let text = format!(
        r#"
        onnxruntime = "{lib}"
        [relative_geometry]
        backend = "onnx"
        model = "{models}/points.onnx"
        input = "image"
        output = "points"
        output_kind = "point_map"
        intrinsics_output = "intrinsics"
        [metric_depth]
        backend = "remote"
        url = "{url}"
        model = "metric"
        "#,
        lib = onnx.library.display(),
        models = onnx.models.display(),
        url = server.url
    );
    let config = la3d_models::ModelsConfig::parse(&text).unwrap();
    let sources = Sources {
        artifacts: None,
        images: Some(dir.join("images")),
        scene_cache: Some(dir.join("cache")),
        models: Models::load(&config).unwrap(),
    };
    let image = la3d_formats::coco::Image {
        id: 5,
        file_name: "a.png".into(),
        width: w,
        height: h,
        k: None,
    };
    let (scene, summary) = run_scene(&sources, &image, &PipelineConfig::default()).unwrap();
    // The camera is the ONNX model's normalised intrinsics at the image's size.
    let expected = la3d_geometry::PinholeCamera::from_normalized(
        [[0.9, 0.0, 0.5], [0.0, 1.2, 0.5], [0.0, 0.0, 1.0]],
        w,
        h,
    )
    .unwrap();
    assert!(
        (scene.camera.fx - expected.fx).abs() < 1e-4
            && (scene.camera.cy - expected.cy).abs() < 1e-4
    );
    // The remote model got that focal length; alignment scales the relative depth onto
    // its answer: formula * fx / 100 at every pixel.
    let scale = scene.camera.fx / 100.0;
    assert!(
        (scene.alignment_scale - scale).abs() < 1e-4 * scale,
        "{}",
        scene.alignment_scale
    );
    for (i, p) in img.pixels().enumerate() {
        let want = f64::from(formula(p)) * scale;
        assert!(
            (f64::from(scene.depth.values_m[i]) - want).abs() < 1e-4 * want,
            "pixel {i}"
        );
    }
    assert_eq!(
        summary.depth_source,
        la3d_pipeline::jobs::DepthSource::SceneCache
    );
    assert!(dir
        .join("cache/a")
        .join(la3d_pipeline::jobs::SCENE_DEPTH_FILE)
        .is_file());
    const SCENE_FILE_NAME: &str = la3d_pipeline::jobs::SCENE_DEPTH_FILE;
    let back = la3d_pipeline::jobs::load_scene(&sources, &image, &summary).unwrap();
    let bits =
        |d: &la3d_geometry::DepthMap| d.values_m.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    assert!(
        bits(&back.depth) == bits(&scene.depth),
        "the object jobs see the scene's depth"
    );
    // The cache deleted under a running dataset: the object job's error asks for the scene
    // to run again (transient), instead of an artifact error that kills the object.
    std::fs::remove_dir_all(dir.join("cache/a")).unwrap();
    let gone = la3d_pipeline::jobs::load_scene(&sources, &image, &summary).unwrap_err();
    assert_eq!(
        gone.code,
        la3d_pipeline::jobs::SCENE_OUTPUT_MISSING,
        "{gone}"
    );
    assert!(
        gone.transient && gone.message.contains(SCENE_FILE_NAME),
        "{gone}"
    );

    // A metric server that is down: a transient error for the queue to retry.
    let down = la3d_models::ModelsConfig::parse(&text.replace("\"metric\"", "\"down\"")).unwrap();
    let mut cfg = down.clone();
    if let la3d_models::config::DepthBackend::Remote(r) = &mut cfg.metric_depth {
        r.retries = 1;
        r.backoff_ms = 5;
    }
    let err = run_scene(
        &Sources {
            models: Models::load(&cfg).unwrap(),
            ..sources.clone()
        },
        &image,
        &PipelineConfig::default(),
    )
    .unwrap_err();
    assert!(
        err.transient && err.code == "model_error" && err.message.contains("overloaded"),
        "{err}"
    );
    // An image whose size disagrees with its record, and a run without an images folder.
    let wrong = la3d_formats::coco::Image {
        width: w + 1,
        ..image.clone()
    };
    let err = run_scene(&sources, &wrong, &PipelineConfig::default()).unwrap_err();
    assert!(
        err.code == "image_error" && err.message.contains("a.png") && err.message.contains("65x48"),
        "{err}"
    );
    // A COCO record whose file name leaves the images folder is refused, naming the
    // record and the field, before anything outside is opened.
    img.save(dir.join("outside.png")).unwrap();
    for file_name in [
        "../outside.png",
        &dir.join("outside.png").display().to_string(),
    ] {
        let escaping = la3d_formats::coco::Image {
            file_name: file_name.to_string(),
            ..image.clone()
        };
        let err = run_scene(&sources, &escaping, &PipelineConfig::default()).unwrap_err();
        assert!(
            err.code == "image_error"
                && err.message.contains("image 5: field `file_name`")
                && err.message.contains("only a file name under"),
            "{file_name}: {err}"
        );
    }
    let err = run_scene(
        &Sources {
            images: None,
            ..sources.clone()
        },
        &image,
        &PipelineConfig::default(),
    )
    .unwrap_err();
    assert!(
        err.code == "image_error" && err.message.contains("images folder"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// The elevation double of [`FixedElevation`], counting its calls and keeping the crops.
struct CountingElevation {
    calls: std::sync::atomic::AtomicUsize,
    crop_sizes: Mutex<Vec<(u32, u32)>>,
}

impl la3d_models::ElevationModel for CountingElevation {
    fn elevation_deg(&self, crop: &RgbaImage) -> Result<f64, ModelError> {
        self.calls.fetch_add(1, Ordering::SeqCst);
        self.crop_sizes.lock().unwrap().push(crop.dimensions());
        Ok(ELEVATION_DEG)
    }
}

/// An elevation model the run configures is used whenever the pose needs an elevation,
/// also when the mesh comes from the artifacts folder (it was called only beside an
/// image-to-3D model), on the reference's 512 x 512 crop.
#[test]
fn a_configured_elevation_model_is_called_with_an_artifacts_mesh() {
    let dir = la3d_testkit::temp_dir("models-elevation");
    let pose = cuboid_pose(30.0, ELEVATION_DEG, Vector3::new(0.3, 0.4, 5.0));
    let (coco, truth) = write_cuboid_scene(&dir, &pose);
    let objects = dir.join("artifacts/scene/objects");
    std::fs::create_dir_all(&objects).unwrap();
    std::fs::write(
        objects.join(format!("{}.glb", coco.annotations[0].id)),
        la3d_geometry::mesh::mesh_to_glb(&la3d_testkit::cuboid::coloured_cuboid()),
    )
    .unwrap();
    let elevation = Arc::new(CountingElevation {
        calls: Default::default(),
        crop_sizes: Mutex::new(Vec::new()),
    });
    let sources = Sources {
        artifacts: Some(dir.join("artifacts")),
        images: Some(dir.join("images")),
        scene_cache: None,
        models: Models {
            elevation: Some(elevation.clone()),
            ..Models::default()
        },
    };
    let config = PipelineConfig {
        model_free_pose: true,
        ..Default::default()
    };
    let outcome = label_cuboid(&sources, &coco, &config);
    let ObjectOutcome::Labelled { annotation } = outcome else {
        panic!("{outcome:?}")
    };
    assert_eq!(
        annotation.diagnostics.as_ref().unwrap()["pose"],
        "model_free"
    );
    assert_eq!(elevation.calls.load(Ordering::SeqCst), 1);
    assert_eq!(*elevation.crop_sizes.lock().unwrap(), vec![(512, 512)]);
    let iou = iou_omni3d(
        &la3d_formats::coco3d::corners_of(&annotation.bbox3D_cam),
        &truth.truth.corners(),
    );
    assert!(iou > 0.5, "IoU {iou}");
    std::fs::remove_dir_all(&dir).ok();
}
