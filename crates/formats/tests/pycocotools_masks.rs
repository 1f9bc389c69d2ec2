//! Mask decoding against pycocotools, bit for bit (fixture: scripts/fixtures/coco_masks.py).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use la3d_formats::mask::{decode_segmentation, Segmentation};
use serde_json::Value;

fn segmentation(v: &Value) -> Segmentation {
    if let Some(polys) = v.as_array() {
        return Segmentation::Polygons(
            polys
                .iter()
                .map(|p| {
                    p.as_array()
                        .unwrap()
                        .iter()
                        .map(|x| x.as_f64().unwrap())
                        .collect()
                })
                .collect(),
        );
    }
    let size = v["size"].as_array().unwrap();
    let (height, width) = (
        size[0].as_u64().unwrap() as u32,
        size[1].as_u64().unwrap() as u32,
    );
    match &v["counts"] {
        Value::String(s) => Segmentation::Compressed {
            height,
            width,
            counts: s.clone(),
        },
        Value::Array(a) => Segmentation::Counts {
            height,
            width,
            counts: a.iter().map(|x| x.as_u64().unwrap() as u32).collect(),
        },
        other => panic!("unexpected counts {other}"),
    }
}

#[test]
fn every_segmentation_form_decodes_as_pycocotools_does() {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/coco_masks.json");
    let fixture: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let cases = fixture["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 400);
    let mut forms = [0usize; 3];
    for (i, c) in cases.iter().enumerate() {
        let (h, w) = (
            c["height"].as_u64().unwrap() as u32,
            c["width"].as_u64().unwrap() as u32,
        );
        let seg = segmentation(&c["segmentation"]);
        forms[match seg {
            Segmentation::Polygons(_) => 0,
            Segmentation::Counts { .. } => 1,
            Segmentation::Compressed { .. } => 2,
        }] += 1;
        let rle = decode_segmentation(&seg, h, w).unwrap_or_else(|e| panic!("case {i}: {e}"));
        assert_eq!(
            rle.to_compressed_string(),
            c["counts_string"].as_str().unwrap(),
            "case {i}: RLE differs"
        );
        assert_eq!(rle.area(), c["area"].as_u64().unwrap(), "case {i}: area");
        let bbox: Vec<f64> = c["bbox"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(rle.bbox_xywh().to_vec(), bbox, "case {i}: bbox");
        let mask = rle.to_mask();
        assert_eq!(mask.area(), c["set_pixels"].as_u64().unwrap(), "case {i}");
        let row_sums: Vec<u64> = (0..h)
            .map(|r| (0..w).filter(|&col| mask.get(r, col)).count() as u64)
            .collect();
        let want: Vec<u64> = c["row_sums"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect();
        assert_eq!(row_sums, want, "case {i}: rows differ (orientation)");
        // And back: encoding the decoded mask reproduces the runs.
        assert_eq!(mask.to_run_length(), rle, "case {i}: re-encoding");
    }
    assert!(forms.iter().all(|&n| n >= 100), "{forms:?}");
}
