//! The ONNX backend on real tiny models (built by `scripts/onnx_test_models.py`) in the real
//! runtime: every number predicted from the model's formula.

use la3d_models::onnx::{DenseConfig, DenseOutput, OnnxDense, OnnxTiled, TiledConfig};
use la3d_models::{
    MetricDepthModel, ModelError, Models, ModelsConfig, RelativeGeometryModel, RgbImage,
    SuperResolutionModel,
};
use la3d_testkit::{onnx_setup, OnnxSetup};

/// A seeded pseudo-random image (a small LCG, so the test needs no RNG crate).
fn noise_image(w: u32, h: u32, seed: u64) -> RgbImage {
    let mut state = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    RgbImage::from_fn(w, h, |_, _| {
        image::Rgb([0, 1, 2].map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 56) as u8
        }))
    })
}

fn dense(setup: &OnnxSetup, file: &str, output: &str, kind: DenseOutput) -> DenseConfig {
    DenseConfig {
        model: setup.models.join(file),
        input: "image".into(),
        output: output.into(),
        output_kind: kind,
        intrinsics_output: None,
        focal_input: None,
        mask_output: None,
        mask_threshold: 0.5,
        metric_scale_output: None,
        fov_output: None,
        constants: Default::default(),
        constants_optional: false,
        size: None,
        resize: Default::default(),
        multiple_of: 1,
        input_filter: Default::default(),
        output_resize: Default::default(),
        scale: 1.0 / 255.0,
        mean: [0.0; 3],
        std: [1.0; 3],
        threads: 1,
        execution_providers: Vec::new(),
        preset: None,
    }
}

fn formula(p: &image::Rgb<u8>) -> f32 {
    0.5 + 2.0 * f32::from(p.0[0]) / 255.0 + f32::from(p.0[1]) / 255.0
}

#[test]
fn depth_inverse_depth_and_point_maps_give_the_models_depth_per_pixel() {
    let Some(setup) = onnx_setup() else { return };
    let seed = 11;
    eprintln!("seed {seed}");
    let img = noise_image(23, 17, seed);
    let lib = Some(setup.library.as_path());
    let depth = OnnxDense::load(
        dense(&setup, "depth.onnx", "depth", DenseOutput::Depth),
        lib,
    )
    .unwrap();
    let inverse = OnnxDense::load(
        dense(
            &setup,
            "inverse_depth.onnx",
            "inverse",
            DenseOutput::InverseDepth,
        ),
        lib,
    )
    .unwrap();
    let mut points_config = dense(&setup, "points.onnx", "points", DenseOutput::PointMap);
    points_config.intrinsics_output = Some("intrinsics".into());
    let points = OnnxDense::load(points_config, lib).unwrap();
    for model in [&depth, &inverse, &points] {
        let out = model.relative_geometry(&img).unwrap();
        assert_eq!((out.depth.width, out.depth.height), (23, 17));
        for (i, p) in img.pixels().enumerate() {
            let got = out.depth.values_m[i];
            assert!(
                (got - formula(p)).abs() < 1e-5,
                "pixel {i}: {got} vs {}",
                formula(p)
            );
        }
    }
    let k = points
        .relative_geometry(&img)
        .unwrap()
        .k_normalised
        .unwrap();
    let expected = [[0.9, 0.0, 0.5], [0.0, 1.2, 0.5], [0.0, 0.0, 1.0]];
    for r in 0..3 {
        for c in 0..3 {
            assert!((k[r][c] - expected[r][c]).abs() < 1e-6);
        }
    }
}

#[test]
fn a_fixed_size_model_gets_the_resized_image_and_the_focal_length_in_its_own_pixels() {
    let Some(setup) = onnx_setup() else { return };
    let mut config = dense(&setup, "metric_focal.onnx", "depth", DenseOutput::Depth);
    config.size = Some([32, 32]);
    config.focal_input = Some("f_px".into());
    let model = OnnxDense::load(config, Some(&setup.library)).unwrap();
    // A flat image: R = 51, G = 102, so the formula is 0.5 + 0.4 + 0.4 = 1.3 everywhere.
    let img = RgbImage::from_pixel(64, 48, image::Rgb([51, 102, 7]));
    // 300 px in the 64-px-wide image is 150 px in the model's 32-px input: depth 1.3 * 1.5.
    let out = model.metric_depth(&img, Some(300.0)).unwrap();
    assert_eq!((out.depth.width, out.depth.height), (64, 48));
    for v in &out.depth.values_m {
        assert!((v - 1.95).abs() < 1e-4, "{v}");
    }
    assert_eq!(out.focal_px, Some(300.0));
    let missing = model.metric_depth(&img, None).unwrap_err();
    assert!(matches!(missing, ModelError::Config { .. }), "{missing}");
    assert!(missing.to_string().contains("focal"), "{missing}");
}

fn tiled(setup: &OnnxSetup, file: &str, overlap: u32) -> TiledConfig {
    TiledConfig {
        model: setup.models.join(file),
        input: "lr".into(),
        output: "hr".into(),
        factor: 4,
        tile: 16,
        overlap,
        scale: 1.0 / 255.0,
        mean: [0.0; 3],
        std: [1.0; 3],
        threads: 1,
        execution_providers: Vec::new(),
    }
}

#[test]
fn tiled_super_resolution_of_a_pixelwise_model_equals_the_model_on_every_pixel() {
    let Some(setup) = onnx_setup() else { return };
    // 50 x 37 needs 4 x 3 tiles of 16 with overlap 4, the last ones flush with the edge and
    // padded nowhere; 9 x 5 is smaller than one tile and padded by repeating its edge.
    for (w, h) in [(50, 37), (9, 5)] {
        let img = noise_image(w, h, 3);
        let sr = OnnxTiled::load(tiled(&setup, "sr_invert.onnx", 4), Some(&setup.library)).unwrap();
        let up = sr.upscale(&img).unwrap();
        assert_eq!(up.dimensions(), (w * 4, h * 4));
        for (x, y, p) in up.enumerate_pixels() {
            let src = img.get_pixel(x / 4, y / 4).0;
            assert_eq!(p.0, src.map(|v| 255 - v), "pixel ({x}, {y})");
        }
    }
}

/// The 3x3 box blur with zero padding on the whole image, then nearest x4: what one tile
/// as large as the image would give.
fn blur_x4(img: &RgbImage) -> Vec<[f32; 3]> {
    let (w, h) = img.dimensions();
    let mut out = Vec::new();
    for y in 0..h * 4 {
        for x in 0..w * 4 {
            let (cx, cy) = ((x / 4) as i64, (y / 4) as i64);
            let mut s = [0.0f32; 3];
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (sx, sy) = (cx + dx, cy + dy);
                    if sx >= 0 && sy >= 0 && sx < w as i64 && sy < h as i64 {
                        let p = img.get_pixel(sx as u32, sy as u32).0;
                        for c in 0..3 {
                            s[c] += f32::from(p[c]) / 9.0;
                        }
                    }
                }
            }
            out.push(s);
        }
    }
    out
}

fn errors(up: &RgbImage, expected: &[[f32; 3]]) -> (f32, f32) {
    let mut max = 0.0f32;
    let mut sum = 0.0f32;
    for (p, e) in up.pixels().zip(expected) {
        for (got, want) in p.0.iter().zip(e) {
            let d = (f32::from(*got) - want).abs();
            max = max.max(d);
            sum += d;
        }
    }
    (max, sum / (expected.len() * 3) as f32)
}

#[test]
fn overlap_blending_hides_the_seams_of_a_model_that_looks_at_neighbours() {
    let Some(setup) = onnx_setup() else { return };
    let img = noise_image(61, 45, 5);
    let expected = blur_x4(&img);
    let run = |overlap| {
        let sr =
            OnnxTiled::load(tiled(&setup, "sr_blur.onnx", overlap), Some(&setup.library)).unwrap();
        errors(&sr.upscale(&img).unwrap(), &expected)
    };
    let (max_blend, mean_blend) = run(6);
    let (max_cut, mean_cut) = run(0);
    eprintln!("overlap 6: max {max_blend:.1} mean {mean_blend:.3}; overlap 0: max {max_cut:.1} mean {mean_cut:.3}");
    // Without overlap every seam pixel sees the tile's zero padding (a third of its value
    // lost); blended, the padded pixels carry little weight.
    assert!(mean_blend < 0.15 * mean_cut, "{mean_blend} vs {mean_cut}");
    assert!(max_blend < 0.2 * max_cut, "{max_blend} vs {max_cut}");
    assert!(mean_blend < 0.75, "{mean_blend}");
}

#[test]
fn a_model_that_answers_the_wrong_shape_or_lacks_a_name_is_a_clear_error() {
    let Some(setup) = onnx_setup() else { return };
    let lib = Some(setup.library.as_path());
    let x2 = OnnxTiled::load(tiled(&setup, "sr_x2.onnx", 4), lib).unwrap();
    let err = x2.upscale(&noise_image(20, 20, 1)).unwrap_err();
    let text = err.to_string();
    assert!(matches!(err, ModelError::BadResponse { .. }), "{text}");
    assert!(
        text.contains("sr_x2.onnx") && text.contains("`hr`") && text.contains("[1, 3, 64, 64]"),
        "{text}"
    );
    let mut wrong = dense(&setup, "depth.onnx", "depth", DenseOutput::Depth);
    wrong.input = "img".into();
    let err = OnnxDense::load(wrong, lib).err().unwrap().to_string();
    assert!(
        err.contains("no input `img`") && err.contains("\"image\""),
        "{err}"
    );
    let mut wrong = dense(&setup, "depth.onnx", "depth", DenseOutput::Depth);
    wrong.model = setup.models.join("absent.onnx");
    let err = OnnxDense::load(wrong, lib).err().unwrap().to_string();
    assert!(err.contains("absent.onnx"), "{err}");
}

#[test]
fn a_models_file_wires_onnx_depth_and_tiled_super_resolution() {
    let Some(setup) = onnx_setup() else { return };
    let text = format!(
        r#"
        onnxruntime = "{lib}"
        [relative_geometry]
        backend = "onnx"
        model = "points.onnx"
        input = "image"
        output = "points"
        output_kind = "point_map"
        intrinsics_output = "intrinsics"
        [super_resolution]
        backend = "onnx"
        model = "sr_invert.onnx"
        input = "lr"
        output = "hr"
        tile = 16
        overlap = 4
        "#,
        lib = setup.library.display()
    );
    let file = setup.models.join("models.toml");
    std::fs::write(&file, text).unwrap();
    let models = Models::load(&ModelsConfig::load(&file).unwrap()).unwrap();
    let img = noise_image(30, 20, 9);
    let rel = models
        .relative_geometry
        .as_ref()
        .unwrap()
        .relative_geometry(&img)
        .unwrap();
    assert!((rel.depth.values_m[0] - formula(img.get_pixel(0, 0))).abs() < 1e-5);
    assert!(rel.k_normalised.is_some());
    assert!(
        models.metric_depth.is_none(),
        "metric depth stays with the artifacts"
    );
    let up = models.super_resolution.upscale(&img).unwrap();
    assert_eq!(up.get_pixel(5, 5).0, img.get_pixel(1, 1).0.map(|v| 255 - v));
}

/// A half-precision input is fed float16 (the values rounded as the export would round
/// them), and the answer is the float32 model's to float16's precision.
#[test]
fn a_float16_input_is_fed_half_precision() {
    let Some(setup) = onnx_setup() else { return };
    let seed = 12;
    eprintln!("seed {seed}");
    let img = noise_image(19, 13, seed);
    let lib = Some(setup.library.as_path());
    let full = OnnxDense::load(
        dense(&setup, "depth.onnx", "depth", DenseOutput::Depth),
        lib,
    )
    .unwrap();
    let mut config = dense(&setup, "depth_f16.onnx", "depth", DenseOutput::Depth);
    config.input = "image16".into();
    let half = OnnxDense::load(config, lib).unwrap();
    let a = full.relative_geometry(&img).unwrap().depth;
    let b = half.relative_geometry(&img).unwrap().depth;
    let worst = a
        .values_m
        .iter()
        .zip(&b.values_m)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    // Inputs in [0, 1] carry float16's 2^-11 relative error; depth = 0.5 + 2 R + G.
    assert!(worst > 0.0 && worst < 3.0 * 2f32.powi(-11), "worst {worst}");
}

/// A static input whose sides differ from the size la3d feeds every image is refused at
/// load, naming the input, both shapes and where la3d's come from; the size it takes loads.
/// Without a size (each image at its own), an image of another size is refused by name.
#[test]
fn a_static_input_of_another_size_is_refused_at_load() {
    let Some(setup) = onnx_setup() else { return };
    let lib = Some(setup.library.as_path());
    let config = dense(&setup, "depth_static.onnx", "depth", DenseOutput::Depth);
    let mut wrong = config.clone();
    wrong.size = Some([32, 24]);
    let Err(err) = OnnxDense::load(wrong, lib) else {
        panic!("a 24 x 32 model loaded for 32 x 24 inputs");
    };
    let text = err.to_string();
    assert!(
        text.contains("depth_static.onnx")
            && text.contains("input `image`")
            && text.contains("[1, 3, 32, 24]")
            && text.contains("size = [32, 24]"),
        "{text}"
    );
    let mut right = config.clone();
    right.size = Some([24, 32]);
    let model = OnnxDense::load(right, lib).unwrap();
    let depth = model
        .relative_geometry(&noise_image(40, 30, 3))
        .unwrap()
        .depth;
    assert_eq!((depth.width, depth.height), (40, 30));
    let native = OnnxDense::load(config, lib).unwrap();
    assert!(native.relative_geometry(&noise_image(24, 32, 3)).is_ok());
    let Err(err) = native.relative_geometry(&noise_image(40, 30, 3)) else {
        panic!("a 40 x 30 image fed to a 24 x 32 model");
    };
    assert!(
        matches!(err, ModelError::Config { .. }) && err.to_string().contains("[1, 3, 30, 40]"),
        "{err}"
    );
}

/// A preset's constants are fed only to a model that has them (MoGe's static export has no
/// `num_tokens`), while a constant the file names must be an input.
#[test]
fn a_presets_constant_the_model_lacks_is_left_out() {
    let Some(setup) = onnx_setup() else { return };
    let lib = setup.library.display().to_string();
    let file = |constants: &str| {
        format!(
            "onnxruntime = \"{lib}\"\n[relative_geometry]\nbackend = \"onnx\"\npreset = \"moge-1\"\nmodel = \"{}\"\ninput = \"image\"\noutput = \"depth\"\noutput_kind = \"depth\"\nmask_output = \"depth\"\n{constants}",
            setup.models.join("depth.onnx").display()
        )
    };
    let config = ModelsConfig::parse(&file("")).unwrap();
    let models = Models::load(&config).unwrap();
    let geometry = models.relative_geometry.as_ref().unwrap();
    let depth = geometry
        .relative_geometry(&noise_image(9, 7, 4))
        .unwrap()
        .depth;
    assert_eq!((depth.width, depth.height), (9, 7));
    let named = ModelsConfig::parse(&file("constants = { num_tokens = 2500 }\n")).unwrap();
    let text = Models::load(&named).err().unwrap().to_string();
    assert!(text.contains("no input `num_tokens`"), "{text}");
}
