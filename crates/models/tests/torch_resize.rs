//! The dense maps' resampling (Depth Pro's and Depth Anything's post-processing resize the
//! network's output with `torch.nn.functional.interpolate(mode="bilinear")`) against
//! PyTorch itself, on seeded maps with steep edges next to tiny values, where float32
//! arithmetic in another order shows: far depth is 1 / a tiny inverse depth.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::process::Command;

use la3d_models::{resample_map, resample_map_bicubic, resize_torch_u8, PilFilter, RgbImage};

/// A map of smooth ramps, steps and values near zero (a ReLU head's output).
fn map(w: usize, h: usize, seed: u64) -> Vec<f32> {
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 40) as f32 / (1u64 << 24) as f32
    };
    (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            let r = next();
            if (x / 5 + y / 7) % 3 == 0 {
                1e-3 * r
            } else {
                0.3 + (x as f32 * 0.37 + y as f32 * 0.11).sin().abs() + r
            }
        })
        .collect()
}

fn torch_python() -> Option<std::path::PathBuf> {
    la3d_testkit::process::test_python(
        "LA3D_MODELS_PYTHON",
        "venv-models",
        "LA3D_SKIP_MODEL_SERVERS",
        "scripts/setup-models",
    )
}

fn read_f32(path: &std::path::Path) -> Vec<f32> {
    std::fs::read(path)
        .unwrap()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

fn run(python: &std::path::Path, script: &str) {
    let run = Command::new(python).args(["-c", script]).output().unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
}

#[test]
fn bilinear_resampling_is_torchs() {
    let Some(python) = torch_python() else {
        return;
    };
    let dir = la3d_testkit::temp_dir("torch-resize");
    let seed = 9;
    eprintln!("seed {seed}");
    let cases = [
        ((384, 384), (154, 98), false),
        ((384, 384), (1001, 667), false),
        ((96, 72), (140, 105), false),
        ((37, 29), (640, 481), true),
        ((518, 392), (700, 531), true),
    ];
    let mut worst = 0.0f64;
    for (i, ((w, h), (ow, oh), corners)) in cases.into_iter().enumerate() {
        let values = map(w, h, seed + i as u64);
        let input = dir.join(format!("in{i}.f32"));
        let output = dir.join(format!("out{i}.f32"));
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(&input, bytes).unwrap();
        let script = format!(
            "import numpy as np, torch\n\
             a = torch.from_numpy(np.fromfile({:?}, dtype='<f4').reshape(1, 1, {h}, {w}))\n\
             b = torch.nn.functional.interpolate(a, size=({oh}, {ow}), mode='bilinear', align_corners={})\n\
             b[0, 0].numpy().astype('<f4').tofile({:?})\n",
            input.display().to_string(),
            if corners { "True" } else { "False" },
            output.display().to_string()
        );
        let run = Command::new(&python)
            .args(["-c", &script])
            .output()
            .unwrap();
        assert!(
            run.status.success(),
            "{}",
            String::from_utf8_lossy(&run.stderr)
        );
        let want: Vec<f32> = std::fs::read(&output)
            .unwrap()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let got = resample_map(
            &values,
            (w as u32, h as u32),
            (ow as u32, oh as u32),
            corners,
            f32::is_finite,
        );
        assert_eq!(got.values_m.len(), want.len());
        let (mut differ, mut case_worst) = (0, 0.0f64);
        for (a, b) in got.values_m.iter().zip(&want) {
            if a != b {
                differ += 1;
                let rel = (f64::from(*a) - f64::from(*b)).abs() / f64::from(b.abs()).max(1e-30);
                case_worst = case_worst.max(rel);
            }
        }
        eprintln!("{w}x{h} -> {ow}x{oh} corners {corners}: {differ} of {} differ, worst {case_worst:e} relative", want.len());
        worst = worst.max(case_worst);
    }
    // Bit for bit where PyTorch's kernels fuse multiply-adds (AVX2 builds, as here); an ulp
    // or two elsewhere. Float64 arithmetic was off by up to 5e-3.
    assert!(worst <= 5e-7, "worst {worst:e} relative");
}

/// The bicubic output resize of transformers' depth post-processing
/// (`interpolate(mode="bicubic", align_corners=False)`), up and down.
#[test]
fn bicubic_resampling_is_torchs() {
    let Some(python) = torch_python() else {
        return;
    };
    let dir = la3d_testkit::temp_dir("torch-bicubic");
    let seed = 10;
    eprintln!("seed {seed}");
    let mut worst = 0.0f64;
    for (i, ((w, h), (ow, oh))) in [
        ((518, 392), (140, 105)),
        ((37, 29), (640, 481)),
        ((96, 72), (97, 200)),
    ]
    .into_iter()
    .enumerate()
    {
        let values = map(w, h, seed + i as u64);
        let input = dir.join(format!("in{i}.f32"));
        let output = dir.join(format!("out{i}.f32"));
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(&input, bytes).unwrap();
        run(
            &python,
            &format!(
                "import numpy as np, torch\n\
                 a = torch.from_numpy(np.fromfile({:?}, dtype='<f4').reshape(1, 1, {h}, {w}))\n\
                 b = torch.nn.functional.interpolate(a, size=({oh}, {ow}), mode='bicubic', align_corners=False)\n\
                 b[0, 0].numpy().astype('<f4').tofile({:?})\n",
                input.display().to_string(),
                output.display().to_string()
            ),
        );
        let want = read_f32(&output);
        let got = resample_map_bicubic(
            &values,
            (w as u32, h as u32),
            (ow as u32, oh as u32),
            f32::is_finite,
        );
        let span = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let case = got
            .values_m
            .iter()
            .zip(&want)
            .map(|(a, b)| f64::from((a - b).abs() / span))
            .fold(0.0, f64::max);
        eprintln!("bicubic {w}x{h} -> {ow}x{oh}: worst {case:e} of the range");
        worst = worst.max(case);
    }
    // A few float32 ulps: the order of PyTorch's own sums is not reproduced exactly.
    assert!(worst < 5e-6, "worst {worst:e} of the range");
}

/// torchvision's `resize(antialias=True)` of an 8-bit image, bicubic and bilinear,
/// enlarging and shrinking: PyTorch's 8-bit kernel (transformers' image processors), bit
/// for bit.
#[test]
fn the_8_bit_resize_is_torchvisions() {
    let Some(python) = torch_python() else {
        return;
    };
    let dir = la3d_testkit::temp_dir("torchvision-resize");
    let seed = 11;
    eprintln!("seed {seed}");
    for (i, ((w, h), (ow, oh), filter)) in [
        ((140, 105), (518, 392), PilFilter::Bicubic),
        ((1000, 750), (686, 518), PilFilter::Bicubic),
        ((333, 517), (336, 518), PilFilter::Bicubic),
        ((640, 480), (300, 1000), PilFilter::Bilinear),
    ]
    .into_iter()
    .enumerate()
    {
        let values = map(w * 3, h, seed + i as u64);
        let img = RgbImage::from_fn(w as u32, h as u32, |x, y| {
            let at = |c: usize| (values[y as usize * w * 3 + x as usize * 3 + c] * 97.0) as u8;
            image::Rgb([at(0), at(1), at(2)])
        });
        let input = dir.join(format!("in{i}.png"));
        let output = dir.join(format!("out{i}.raw"));
        img.save(&input).unwrap();
        let mode = if filter == PilFilter::Bicubic {
            "BICUBIC"
        } else {
            "BILINEAR"
        };
        run(
            &python,
            &format!(
                "import numpy as np, torch\n\
                 from PIL import Image\n\
                 import torchvision.transforms.v2.functional as F\n\
                 t = torch.from_numpy(np.asarray(Image.open({:?}).convert('RGB')).copy()).permute(2, 0, 1)\n\
                 r = F.resize(t, [{oh}, {ow}], interpolation=F.InterpolationMode.{mode}, antialias=True)\n\
                 open({:?}, 'wb').write(r.permute(1, 2, 0).contiguous().numpy().tobytes())\n",
                input.display().to_string(),
                output.display().to_string()
            ),
        );
        let want = std::fs::read(&output).unwrap();
        let got = resize_torch_u8(&img, ow as u32, oh as u32, filter);
        let differ = want
            .iter()
            .zip(got.as_raw())
            .filter(|(a, b)| a != b)
            .count();
        assert_eq!(want.len(), got.as_raw().len());
        assert_eq!(
            differ, 0,
            "{w}x{h} -> {ow}x{oh} {mode}: {differ} values differ"
        );
    }
}
