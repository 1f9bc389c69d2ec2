//! The ONNX backend on exports of the real architectures, against what the models' own code
//! gives on the same images. `scripts/fixtures/real_models.py` builds the networks from their
//! PyPI packages with random weights (reduced in depth and width), exports them and runs the
//! packages' `infer()`; its outputs are in `tests/fixtures/real/`.
//!
//! Tolerances, from what was measured on these fixtures: MoGe's shift and focal recovered
//! from PyTorch's own network outputs agree with `infer()`'s to 1e-5 relative (float32);
//! through ONNX Runtime the depth agrees to 5.1e-6 relative at worst (held to 5e-5), the
//! points to 3.0e-5 of z (2e-4), the intrinsics to 5e-5, and the mask is the same pixels;
//! float16 outputs give a median depth error of 0.85 % (held to 2 %). Depth Anything V2's
//! disparity agrees with `infer_image()`'s to 4.2e-7 relative (held to 1e-4). Depth Pro's
//! metric depth agrees with `post_process_depth_estimation`'s to 4.8e-5 relative (held to
//! 1e-4), its focal length to 6.5e-8 (held to 1e-5). SAM's box
//! masks differ from `SamPredictor`'s in at most 0.09 % of the pixels (held to 0.2 %), its
//! scores by 1.5e-5 (held to 1e-4).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::{Path, PathBuf};

use la3d_formats::npy::read_npy;
use la3d_geometry::affine_points::recover_focal_shift;
use la3d_geometry::PinholeCamera;
use la3d_models::{Models, ModelsConfig, RelativeKind};
use la3d_testkit::onnx_setup;
use serde_json::Value;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/real")
}

fn reference() -> Value {
    serde_json::from_slice(&std::fs::read(fixtures().join("reference.json")).unwrap()).unwrap()
}

/// An `.npy` fixture: its shape and values.
fn npy(name: &str) -> (Vec<usize>, Vec<f64>) {
    let path = fixtures().join(name);
    let a = read_npy(&std::fs::read(&path).unwrap()).unwrap_or_else(|e| panic!("{name}: {e}"));
    (a.shape, a.data)
}

fn image(name: &str) -> la3d_models::RgbImage {
    image::open(fixtures().join(name)).unwrap().to_rgb8()
}

/// The models of a models file made of `sections`, on the runtime `library`.
fn load_models(library: &Path, sections: &str) -> Models {
    let text = format!("onnxruntime = \"{}\"\n{sections}", library.display());
    Models::load(&ModelsConfig::parse(&text).unwrap()).unwrap()
}

fn moge2(library: &Path, model: &str, section: &str, num_tokens: u64) -> Models {
    load_models(
        library,
        &format!(
            "[{section}]\nbackend = \"onnx\"\npreset = \"moge-2\"\nmodel = \"{}\"\nconstants = {{ num_tokens = {num_tokens} }}\n",
            fixtures().join(model).display()
        ),
    )
}

/// MoGe's recovery in Rust on the network outputs PyTorch gave: the same shift and focal
/// as `infer()` (the same MINPACK iteration, early stop included).
#[test]
fn moge_focal_and_shift_recovery_matches_infer_on_the_same_network_outputs() {
    let reference = reference();
    for (i, r) in reference["moge2"].as_array().unwrap().iter().enumerate() {
        let (shape, points) = npy(&format!("moge2_{i}_raw_points.npy"));
        let (_, mask) = npy(&format!("moge2_{i}_raw_mask.npy"));
        let (h, w) = (shape[0], shape[1]);
        let points: Vec<[f32; 3]> = points
            .chunks_exact(3)
            .map(|p| [p[0] as f32, p[1] as f32, p[2] as f32])
            .collect();
        let mask: Vec<bool> = mask.iter().map(|p| *p > 0.5).collect();
        let found = recover_focal_shift(&points, Some(&mask), w, h, None).unwrap();
        let shift = r["shift_infer"].as_f64().unwrap();
        let focal = r["focal_infer"].as_f64().unwrap();
        // MoGe keeps the shift in float32; 1e-5 relative is a few float32 steps.
        assert!(
            (found.shift - shift).abs() <= 1e-5 * shift.abs().max(1.0),
            "image {i}: shift {} against infer()'s {shift}",
            found.shift
        );
        assert!(
            (found.focal - focal).abs() <= 1e-5 * focal.abs(),
            "image {i}: focal {} against infer()'s {focal}",
            found.focal
        );
        // The converged optimum is elsewhere (random weights): matching the early stop is
        // what makes la3d's depth MoGe's.
        let converged = r["shift_converged"].as_f64().unwrap();
        assert!(
            (converged - shift).abs() > 1.0,
            "image {i}: {converged} {shift}"
        );
    }
}

/// The whole MoGe-2 export through la3d's ONNX backend (`preset = "moge-2"`): the mask,
/// depth, intrinsics and points `infer()` gives.
#[test]
fn a_moge2_export_gives_the_depth_intrinsics_mask_and_points_of_infer() {
    let Some(onnx) = onnx_setup() else {
        return;
    };
    let reference = reference();
    for section in ["relative_geometry", "metric_depth"] {
        for (i, r) in reference["moge2"].as_array().unwrap().iter().enumerate() {
            let models = moge2(
                &onnx.library,
                "moge2.onnx",
                section,
                r["num_tokens"].as_u64().unwrap(),
            );
            let img = image(r["image"].as_str().unwrap());
            let (w, h) = (img.width(), img.height());
            let (depth, k) = if section == "relative_geometry" {
                let g = models
                    .relative_geometry
                    .as_ref()
                    .unwrap()
                    .relative_geometry(&img)
                    .unwrap();
                assert_eq!(g.kind, RelativeKind::Depth);
                (g.depth, g.k_normalised)
            } else {
                let m = models
                    .metric_depth
                    .as_ref()
                    .unwrap()
                    .metric_depth(&img, None)
                    .unwrap();
                (m.depth, None)
            };
            assert_eq!((depth.width, depth.height), (w, h));
            let (_, want_depth) = npy(&format!("moge2_{i}_depth.npy"));
            let (_, want_mask) = npy(&format!("moge2_{i}_mask.npy"));
            let (_, want_points) = npy(&format!("moge2_{i}_points.npy"));
            // The mask: the same pixels, but for probabilities within float noise of 0.5.
            let disagree = (0..want_mask.len())
                .filter(|&p| (want_mask[p] > 0.5) != depth.values_m[p].is_finite())
                .count();
            assert!(
                disagree * 1000 <= want_mask.len(),
                "image {i} ({section}): {disagree} of {} pixels' validity differ",
                want_mask.len()
            );
            let mut worst = 0.0f64;
            for (ours, &theirs) in depth.values_m.iter().zip(&want_depth) {
                let ours = f64::from(*ours);
                if ours.is_finite() && theirs.is_finite() {
                    worst = worst.max((ours - theirs).abs() / theirs.abs());
                }
            }
            // ONNX Runtime against PyTorch on the network, then the same recovery.
            eprintln!("image {i} ({section}): depth {worst:e} relative, {disagree} pixels' validity differ");
            assert!(
                worst < 5e-5,
                "image {i} ({section}): depth off by {worst:e} relative"
            );
            if let Some(k) = k {
                let want = r["intrinsics"].as_array().unwrap();
                for (row, want_row) in want.iter().enumerate() {
                    for (col, v) in want_row.as_array().unwrap().iter().enumerate() {
                        let v = v.as_f64().unwrap();
                        assert!(
                            (k[row][col] - v).abs() <= 5e-5 * v.abs().max(1e-3),
                            "image {i}: K[{row}][{col}] {} against {v}",
                            k[row][col]
                        );
                    }
                }
                // Points from la3d's depth and camera: MoGe's own (force_projection).
                let camera = PinholeCamera::from_normalized(k, w, h).unwrap();
                let scale = r["metric_scale"].as_f64().unwrap();
                let mut worst_point = 0.0f64;
                for row in 0..h {
                    for col in 0..w {
                        let p = (row * w + col) as usize;
                        let z = f64::from(depth.values_m[p]);
                        if !(z.is_finite() && want_depth[p].is_finite()) {
                            continue;
                        }
                        let ours = camera.unproject(
                            &la3d_geometry::Point2::new(f64::from(col), f64::from(row)),
                            z,
                        );
                        let theirs = &want_points[3 * p..3 * p + 3];
                        let dist = ((ours.x - theirs[0]).powi(2)
                            + (ours.y - theirs[1]).powi(2)
                            + (ours.z - theirs[2]).powi(2))
                        .sqrt();
                        worst_point = worst_point.max(dist / theirs[2].abs());
                    }
                }
                eprintln!("image {i}: points {worst_point:e} of z");
                assert!(
                    worst_point < 2e-4,
                    "image {i}: points off by {worst_point:e} of z"
                );
                assert!(scale > 0.0);
            }
        }
    }
}

/// A half-precision deployment: the same export with float16 outputs is read (widened
/// exactly) and gives MoGe's depth to float16's precision.
#[test]
fn a_moge2_export_with_float16_outputs_is_read() {
    let Some(onnx) = onnx_setup() else {
        return;
    };
    let r = &reference()["moge2"][0];
    let models = moge2(
        &onnx.library,
        "moge2_fp16_outputs.onnx",
        "relative_geometry",
        300,
    );
    let g = models
        .relative_geometry
        .as_ref()
        .unwrap()
        .relative_geometry(&image(r["image"].as_str().unwrap()))
        .unwrap();
    let (_, want) = npy("moge2_0_depth.npy");
    let mut errors: Vec<f64> = (0..want.len())
        .filter(|&p| want[p].is_finite() && g.depth.values_m[p].is_finite())
        .map(|p| (f64::from(g.depth.values_m[p]) - want[p]).abs() / want[p])
        .collect();
    let valid = r["valid_pixels"].as_u64().unwrap() as usize;
    assert!(
        errors.len() * 100 >= valid * 98,
        "{} pixels valid in both, infer() has {valid}",
        errors.len()
    );
    errors.sort_by(f64::total_cmp);
    let median = errors[errors.len() / 2];
    eprintln!("float16 outputs: median relative depth error {median:e}");
    assert!(median < 2e-2, "median relative depth error {median:e}");
}

/// A models file for a real export names what it lacks: a constant input left out, an
/// output the model does not have, an affine model offered as metric depth.
#[test]
fn a_wrong_models_file_for_a_real_export_is_named_at_load() {
    let Some(onnx) = onnx_setup() else {
        return;
    };
    let model = fixtures().join("moge2.onnx");
    let load = |body: &str| {
        let text = format!(
            "onnxruntime = \"{}\"\n{body}\nmodel = \"{}\"\n",
            onnx.library.display(),
            model.display()
        );
        ModelsConfig::parse(&text)
            .map_err(|e| e.to_string())
            .and_then(|c| Models::load(&c).map_err(|e| e.to_string()))
    };
    let Err(err) = load("[relative_geometry]\nbackend = \"onnx\"\npreset = \"moge-2\"\nmetric_scale_output = \"scale\"") else {
        panic!("a missing output was accepted");
    };
    assert!(
        err.contains("no output `scale`") && err.contains("metric_scale"),
        "{err}"
    );
    let Err(err) =
        load("[relative_geometry]\nbackend = \"onnx\"\ninput = \"image\"\noutput = \"points\"")
    else {
        panic!("a missing kind was accepted");
    };
    assert!(
        err.contains("output_kind") && err.contains("preset"),
        "{err}"
    );
    let Err(err) = load("[metric_depth]\nbackend = \"onnx\"\npreset = \"moge-2\"\nmetric_scale_output = \"mask\"\nmask_output = \"metric_scale\"\noutput_kind = \"affine_disparity\"") else {
        panic!("affine disparity was accepted as metric depth");
    };
    assert!(err.contains("not metric"), "{err}");
}

/// The Depth Anything V2 export through la3d (`preset = "depth-anything-v2"`): the
/// disparity `infer_image()` gives (its resize rule, OpenCV's cubic filter, ImageNet
/// normalisation, the output resized back with aligned corners), marked affine for the
/// scene stage's scale-and-shift alignment.
#[test]
fn a_depth_anything_v2_export_gives_the_disparity_of_infer_image() {
    let Some(onnx) = onnx_setup() else {
        return;
    };
    let models = load_models(
        &onnx.library,
        &format!(
            "[relative_geometry]\nbackend = \"onnx\"\npreset = \"depth-anything-v2\"\nmodel = \"{}\"\n",
            fixtures().join("depth_anything_v2.onnx").display()
        ),
    );
    let reference = reference();
    for (i, r) in reference["depth_anything_v2"]["images"]
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
    {
        let img = image(r["image"].as_str().unwrap());
        let g = models
            .relative_geometry
            .as_ref()
            .unwrap()
            .relative_geometry(&img)
            .unwrap();
        assert_eq!(g.kind, RelativeKind::AffineDisparity);
        assert_eq!(g.k_normalised, None);
        let (_, want) = npy(&format!("depth_anything_v2_{i}_disparity.npy"));
        assert_eq!(want.len(), g.depth.values_m.len());
        let mut worst = 0.0f64;
        for (ours, theirs) in g.depth.values_m.iter().zip(&want) {
            worst = worst.max((f64::from(*ours) - theirs).abs() / theirs.abs().max(1e-6));
        }
        eprintln!("Depth Anything image {i}: disparity {worst:e} relative");
        assert!(
            worst < 1e-4,
            "image {i}: disparity off by {worst:e} relative"
        );
    }
}

/// Depth Anything V2 as transformers runs it, through the `depth-anything-v2-transformers`
/// preset: the processor's input size for each shape (it keeps the side whose scale is
/// nearer 1, where the original package's rule takes the lower bound), its input tensor
/// (Pillow's bicubic, ImageNet statistics), and the disparity `post_process_depth_estimation`
/// resizes back bicubically, on a static export at the size the processor picked.
#[test]
fn a_transformers_depth_anything_v2_export_gives_the_disparity_of_its_post_processing() {
    let Some(onnx) = onnx_setup() else {
        return;
    };
    let reference = reference();
    let r = &reference["depth_anything_v2_transformers"];
    let models = load_models(
        &onnx.library,
        &format!(
            "[relative_geometry]\nbackend = \"onnx\"\npreset = \"depth-anything-v2-transformers\"\nmodel = \"{}\"\n",
            fixtures().join("depth_anything_v2_transformers.onnx").display()
        ),
    );
    let img = image(r["image"].as_str().unwrap());
    let g = models
        .relative_geometry
        .as_ref()
        .unwrap()
        .relative_geometry(&img)
        .unwrap();
    assert_eq!(g.kind, RelativeKind::AffineDisparity);
    let (_, want) = npy("depth_anything_v2_transformers_0_disparity.npy");
    assert_eq!(want.len(), g.depth.values_m.len());
    let (lo, hi) = want
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(*v), b.max(*v)));
    let span = hi - lo;
    let mut worst = 0.0f64;
    let mut errors: Vec<f64> = Vec::with_capacity(want.len());
    for (ours, theirs) in g.depth.values_m.iter().zip(&want) {
        let e = (f64::from(*ours) - theirs).abs() / span;
        worst = worst.max(e);
        errors.push(e);
    }
    errors.sort_by(f64::total_cmp);
    let median = errors[errors.len() / 2];
    eprintln!(
        "Depth Anything (transformers): disparity {median:e} median, {worst:e} worst, of its span {span}"
    );
    assert!(worst < 1e-4, "disparity off by {worst:e} of its span");
    assert!(median < 1e-6, "median {median:e} of its span");
}

/// Depth Pro (transformers' port) through the `depth-pro` preset as metric depth: with no
/// focal length the depth of `post_process_depth_estimation` and its focal length from the
/// field of view; with one given, the depth ml-depth-pro's `infer(f_px=...)` makes.
#[test]
fn a_depth_pro_export_gives_the_metric_depth_and_focal_of_its_post_processing() {
    let Some(onnx) = onnx_setup() else {
        return;
    };
    let reference = reference();
    let side = reference["depth_pro"]["side"].as_u64().unwrap();
    let models = load_models(
        &onnx.library,
        &format!(
            "[metric_depth]\nbackend = \"onnx\"\npreset = \"depth-pro\"\nmodel = \"{}\"\nsize = [{side}, {side}]\n",
            fixtures().join("depth_pro.onnx").display()
        ),
    );
    let model = models.metric_depth.as_ref().unwrap();
    let worst_relative = |ours: &[f32], want: &[f64]| {
        assert_eq!(ours.len(), want.len());
        ours.iter()
            .zip(want)
            .map(|(a, b)| (f64::from(*a) - b).abs() / b.abs())
            .fold(0.0f64, f64::max)
    };
    for (i, r) in reference["depth_pro"]["images"]
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
    {
        let img = image(r["image"].as_str().unwrap());
        let estimated = model.metric_depth(&img, None).unwrap();
        let focal = estimated.focal_px.unwrap();
        let want_focal = r["focal_length_px"].as_f64().unwrap();
        let (_, want) = npy(&format!("depth_pro_{i}_depth.npy"));
        let worst = worst_relative(&estimated.depth.values_m, &want);
        eprintln!(
            "Depth Pro image {i}: depth {worst:e} relative, focal {focal} px against {want_focal}"
        );
        assert!(worst < 1e-5, "image {i}: depth off by {worst:e} relative");
        assert!(
            (focal - want_focal).abs() / want_focal < 1e-5,
            "image {i}: focal {focal} against {want_focal}"
        );
        let given = r["given_focal_px"].as_f64().unwrap();
        let with_focal = model.metric_depth(&img, Some(given)).unwrap();
        assert_eq!(with_focal.focal_px, Some(given));
        let (_, want) = npy(&format!("depth_pro_{i}_depth_given_focal.npy"));
        let worst = worst_relative(&with_focal.depth.values_m, &want);
        eprintln!("Depth Pro image {i}: depth with focal {given} px {worst:e} relative");
        assert!(
            worst < 1e-5,
            "image {i}: depth with a focal off by {worst:e} relative"
        );
    }
    // As relative geometry the export gives its intrinsics too (the estimated focal).
    let as_relative = load_models(
        &onnx.library,
        &format!(
            "[relative_geometry]\nbackend = \"onnx\"\npreset = \"depth-pro\"\nmodel = \"{}\"\nsize = [{side}, {side}]\n",
            fixtures().join("depth_pro.onnx").display()
        ),
    );
    let img = image("image_0.png");
    let g = as_relative
        .relative_geometry
        .as_ref()
        .unwrap()
        .relative_geometry(&img)
        .unwrap();
    let k = g.k_normalised.unwrap();
    let want_focal = reference["depth_pro"]["images"][0]["focal_length_px"]
        .as_f64()
        .unwrap();
    assert!((k[0][0] * f64::from(img.width()) - want_focal).abs() / want_focal < 1e-5);
    assert_eq!((k[0][2], k[1][2]), (0.5, 0.5));
}

/// SAM through la3d's ONNX backend (`[segmentation]`, the encoder and the prompt decoder
/// as SAM's export script writes them): for a box prompt, the mask and score
/// `SamPredictor.predict(box=, multimask_output=False)` gives.
#[test]
fn a_sam_export_gives_the_masks_of_sam_predictor_for_box_prompts() {
    let Some(onnx) = onnx_setup() else {
        return;
    };
    let models = load_models(
        &onnx.library,
        &format!(
            "[segmentation]\nbackend = \"onnx\"\nencoder = \"{}\"\ndecoder = \"{}\"\n",
            fixtures().join("sam_encoder.onnx").display(),
            fixtures().join("sam_decoder.onnx").display()
        ),
    );
    let sam = models.segmentation.as_ref().unwrap();
    let reference = reference();
    let cases = reference["sam"].as_array().unwrap();
    for image_name in ["image_0.png", "image_1.png", "image_2.png"] {
        let mine: Vec<&Value> = cases.iter().filter(|c| c["image"] == image_name).collect();
        let boxes: Vec<[f64; 4]> = mine
            .iter()
            .map(|c| serde_json::from_value(c["box"].clone()).unwrap())
            .collect();
        let img = image(image_name);
        let masks = sam.segment_boxes(&img, &boxes).unwrap();
        assert_eq!(masks.len(), boxes.len());
        for (case, mask) in mine.iter().zip(&masks) {
            let (_, want) = npy(case["mask"].as_str().unwrap());
            assert_eq!((mask.width, mask.height), (img.width(), img.height()));
            let differ = want
                .iter()
                .zip(&mask.inside)
                .filter(|(w, m)| (**w > 0.5) != **m)
                .count();
            let score = f64::from(mask.score);
            let want_score = case["score"].as_f64().unwrap();
            eprintln!(
                "{image_name} box {:?}: {differ} of {} pixels differ, score {score} against {want_score}",
                case["box"],
                want.len()
            );
            // The encoder's input is resized as SamPredictor resizes it (PIL's bilinear,
            // bit for bit): the masks are its masks.
            assert_eq!(differ, 0, "{differ} pixels differ");
            assert!(
                (score - want_score).abs() < 1e-6,
                "score {score} against {want_score}"
            );
        }
    }
}

/// Execution providers are asked for by name: the CPU provider runs the export as the
/// default does; CUDA and TensorRT on a library without them (the CPU wheel's, which CI
/// has) are refused at load, naming the model and the provider, never run on the CPU
/// instead. (Whether they run is for a machine with a GPU and the onnxruntime-gpu wheel.)
#[test]
fn execution_providers_are_checked_against_the_runtime_library() {
    let Some(onnx) = onnx_setup() else {
        return;
    };
    let load = |providers: &str| {
        let text = format!(
            "onnxruntime = \"{}\"\n[relative_geometry]\nbackend = \"onnx\"\npreset = \"moge-2\"\nmodel = \"{}\"\nconstants = {{ num_tokens = 300 }}\nexecution_providers = {providers}\n",
            onnx.library.display(),
            fixtures().join("moge2.onnx").display()
        );
        Models::load(&ModelsConfig::parse(&text).unwrap())
    };
    let r = &reference()["moge2"][0];
    let img = image(r["image"].as_str().unwrap());
    let cpu = load("[\"cpu\"]").unwrap();
    let (_, want) = npy("moge2_0_depth.npy");
    let depth = cpu
        .relative_geometry
        .as_ref()
        .unwrap()
        .relative_geometry(&img)
        .unwrap()
        .depth;
    let agree = depth
        .values_m
        .iter()
        .zip(&want)
        .filter(|(a, b)| b.is_finite() && (f64::from(**a) - **b).abs() < 5e-5 * b.abs())
        .count();
    assert_eq!(agree, r["valid_pixels"].as_u64().unwrap() as usize);
    for (providers, name) in [
        ("[\"cuda\", \"cpu\"]", "cuda"),
        ("[\"tensorrt\"]", "tensorrt"),
    ] {
        let Err(err) = load(providers) else {
            panic!("{providers} loaded on a CPU-only library");
        };
        let err = err.to_string();
        assert!(
            err.contains("moge2.onnx")
                && err.contains(&format!("execution provider `{name}`"))
                && err.contains("onnxruntime-gpu"),
            "{err}"
        );
    }
}
