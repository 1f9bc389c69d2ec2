//! The dense maps' resampling (Depth Pro's and Depth Anything's post-processing resize the
//! network's output with `torch.nn.functional.interpolate(mode="bilinear")`) against
//! PyTorch itself, on seeded maps with steep edges next to tiny values, where float32
//! arithmetic in another order shows: far depth is 1 / a tiny inverse depth.

use std::process::Command;

use la3d_models::resample_map;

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

#[test]
fn bilinear_resampling_is_torchs() {
    let Some(python) = la3d_testkit::process::test_python(
        "LA3D_MODELS_PYTHON",
        "venv-models",
        "LA3D_SKIP_MODEL_SERVERS",
        "scripts/setup-models",
    ) else {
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
