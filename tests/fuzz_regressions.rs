//! Every input the fuzz targets keep (`fuzz/seeds/`, the minimised corpus the runs grew in
//! `fuzz/corpus/`, and the crashers found in `fuzz/regressions/`) run through the same
//! parsers on the stable toolchain, so that a fixed crash stays fixed in CI
//! (`scripts/fuzz` runs the targets themselves, on nightly).

use std::path::{Path, PathBuf};

fn inputs(target: &str) -> Vec<(PathBuf, Vec<u8>)> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz");
    let mut found = Vec::new();
    for kind in ["seeds", "corpus", "regressions"] {
        let dir = root.join(kind).join(target);
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        for e in entries.flatten() {
            let bytes = std::fs::read(e.path()).unwrap();
            found.push((e.path(), bytes));
        }
    }
    found
}

fn run(target: &str, parse: impl Fn(&[u8])) -> usize {
    let all = inputs(target);
    for (path, bytes) in &all {
        let caught = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| parse(bytes)));
        assert!(caught.is_ok(), "{target}: {} panicked", path.display());
    }
    all.len()
}

#[test]
fn every_kept_fuzz_input_parses_without_a_panic() {
    let mut total = 0;
    total += run("coco_instances", |d| {
        if let Ok(dataset) = la3d_formats::coco::parse_instances("f", d) {
            for a in &dataset.annotations {
                if let (Some(image), Some(seg)) = (
                    dataset.images.iter().find(|i| i.id == a.image_id),
                    &a.segmentation,
                ) {
                    let _ = la3d_formats::mask::decode_segmentation(seg, image.height, image.width);
                }
            }
        }
    });
    total += run("segmentation", |d| {
        if d.len() < 4 {
            return;
        }
        let height = u32::from(u16::from_le_bytes([d[0], d[1]]) % 2048);
        let width = u32::from(u16::from_le_bytes([d[2], d[3]]) % 2048);
        let Ok(text) = std::str::from_utf8(&d[4..]) else {
            return;
        };
        let json = la3d_formats::scenarios::one_annotation_instances(width, height, text);
        if let Ok(dataset) = la3d_formats::coco::parse_instances("f", json.as_bytes()) {
            for a in &dataset.annotations {
                if let Some(seg) = &a.segmentation {
                    if let Ok(rle) = la3d_formats::mask::decode_segmentation(seg, height, width) {
                        let _ = rle.to_mask();
                    }
                }
            }
        }
    });
    total += run("npy", |d| {
        let _ = la3d_formats::npy::read_npy(d);
    });
    total += run("gltf", |d| {
        let _ = la3d_geometry::mesh::mesh_from_gltf(d, &la3d_geometry::mesh::no_external_resources);
    });
    total += run("obj", |d| {
        let mtl = |_: &str| -> Result<Vec<u8>, String> { Ok(d.to_vec()) };
        let _ = la3d_geometry::mesh::mesh_from_obj(d, &mtl);
    });
    total += run("side_json", |d| {
        let _ = la3d_pipeline::artifacts::parse_camera("cam_params.json", d);
        let _ = la3d_pipeline::artifacts::parse_elevation("1.elevation.json", d);
    });
    total += run("box_file", |d| {
        let _ = la3d_formats::boxes::parse_box_file("b.json", d, &|id| Ok(format!("{id}.jpg")));
    });
    total += run("coco3d", |d| {
        let _ = la3d_formats::coco3d::parse_coco3d("gt.json", d);
        let _ = la3d_formats::coco3d::parse_predictions("pred.json", d);
    });
    total += run("oip_answer", |d| {
        let [mode, a, b, rest @ ..] = d else {
            return;
        };
        let json_length = (mode & 1 == 1).then(|| usize::from(u16::from_le_bytes([*a, *b])));
        if let Ok(answer) = la3d_models::remote::Answer::decode("fuzz", rest, json_length, &[]) {
            let side = u32::from(mode >> 4) + 1;
            for name in answer.names() {
                let _ = answer.floats(name);
                let _ = answer.fp32(name);
                let _ = answer.inside(name);
                let _ = answer.bytes(name);
            }
            if answer.has("depth") {
                let _ = answer.depth(side, side);
            }
        }
    });
    assert!(total >= 16, "only {total} kept inputs found");
}
