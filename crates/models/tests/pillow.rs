//! la3d's copy of Pillow's bilinear resize (SAM's predictor resizes its input with it)
//! against Pillow itself, bit for bit, enlarging and shrinking, on seeded noise images.

use std::process::Command;

use la3d_models::resize_pil_bilinear;
use la3d_models::RgbImage;

fn noise(w: u32, h: u32, seed: u64) -> RgbImage {
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([0u32, 1, 2].map(|c| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            // Smooth bands plus noise: edges and flat runs both.
            let band = ((x * (c + 1) + y * 3) % 64 * 4) as u64;
            ((band + (state >> 60)) % 256) as u8
        }))
    })
}

#[test]
fn the_bilinear_resize_is_pillows_bit_for_bit() {
    let Some(python) = la3d_testkit::process::test_python(
        "LA3D_KSERVE_PYTHON",
        "venv-kserve",
        "LA3D_SKIP_KSERVE",
        "scripts/test",
    ) else {
        return;
    };
    let dir = la3d_testkit::temp_dir("pillow-resize");
    let seed = 5;
    eprintln!("seed {seed}");
    // SAM's longest side 1024: small photos enlarged, large ones shrunk; odd factors too.
    let cases = [
        ((140, 105), (1024, 768)),
        ((1600, 1200), (1024, 768)),
        ((37, 53), (715, 1024)),
        ((2000, 301), (1024, 154)),
        ((301, 299), (150, 149)),
        ((64, 48), (64, 97)),
    ];
    let mut float_filter_differs = 0;
    for (i, ((w, h), (ow, oh))) in cases.into_iter().enumerate() {
        let img = noise(w, h, seed + i as u64);
        let input = dir.join(format!("in{i}.png"));
        let output = dir.join(format!("out{i}.raw"));
        img.save(&input).unwrap();
        let script = format!(
            "from PIL import Image\nim = Image.open({:?}).convert('RGB')\nopen({:?}, 'wb').write(im.resize(({ow}, {oh}), Image.BILINEAR).tobytes())\n",
            input.display().to_string(),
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
        let want = std::fs::read(&output).unwrap();
        let got = resize_pil_bilinear(&img, ow, oh);
        let differ = want
            .iter()
            .zip(got.as_raw())
            .filter(|(a, b)| a != b)
            .count();
        assert_eq!(want.len(), got.as_raw().len());
        let triangle = image::imageops::resize(&img, ow, oh, image::imageops::FilterType::Triangle);
        float_filter_differs += want
            .iter()
            .zip(triangle.as_raw())
            .filter(|(a, b)| a != b)
            .count();
        assert_eq!(differ, 0, "{w}x{h} -> {ow}x{oh}: {differ} values differ");
    }
    // What SAM's input was resized with before: not Pillow's.
    assert!(float_filter_differs > 0);
    eprintln!("the image crate's triangle filter: {float_filter_differs} values differ");
}
