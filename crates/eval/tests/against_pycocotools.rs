//! The matching and accumulation engine against pycocotools' COCOeval on 2D boxes
//! (fixture: scripts/fixtures/cocoeval_2d.py). The arrays must be identical.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use la3d_eval::engine::{evaluate, Dt, Gt, Params};
use serde_json::Value;

fn bbox(v: &Value) -> [f64; 4] {
    let a = v.as_array().unwrap();
    std::array::from_fn(|i| a[i].as_f64().unwrap())
}

/// maskApi.c's `bbIou` for non-crowd ground truth, operation for operation.
fn bb_iou(d: &[f64; 4], g: &[f64; 4]) -> f64 {
    let (ga, da) = (g[2] * g[3], d[2] * d[3]);
    let w = (d[2] + d[0]).min(g[2] + g[0]) - d[0].max(g[0]);
    if w <= 0.0 {
        return 0.0;
    }
    let h = (d[3] + d[1]).min(g[3] + g[1]) - d[1].max(g[1]);
    if h <= 0.0 {
        return 0.0;
    }
    let i = w * h;
    i / (da + ga - i)
}

#[test]
fn identical_precision_and_recall_arrays() {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/cocoeval_2d.json");
    let f: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let ids = |v: &Value| -> Vec<u64> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap())
            .collect()
    };
    let images = ids(&f["images"]);
    let categories = ids(&f["categories"]);
    let gt_boxes: Vec<[f64; 4]> = f["gt"]
        .as_array()
        .unwrap()
        .iter()
        .map(|g| bbox(&g["bbox"]))
        .collect();
    let dt_boxes: Vec<[f64; 4]> = f["dt"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| bbox(&d["bbox"]))
        .collect();
    let gts: Vec<Gt> = f["gt"]
        .as_array()
        .unwrap()
        .iter()
        .map(|g| Gt {
            id: g["id"].as_u64().unwrap(),
            image_id: g["image_id"].as_u64().unwrap(),
            category_id: g["category_id"].as_u64().unwrap(),
            ignore: g["iscrowd"].as_u64().unwrap() != 0,
            crowd: false,
            range_value: g["area"].as_f64().unwrap(),
        })
        .collect();
    let dts: Vec<Dt> = f["dt"]
        .as_array()
        .unwrap()
        .iter()
        .zip(&dt_boxes)
        .map(|(d, b)| Dt {
            id: d["id"].as_u64().unwrap(),
            image_id: d["image_id"].as_u64().unwrap(),
            category_id: d["category_id"].as_u64().unwrap(),
            score: d["score"].as_f64().unwrap(),
            range_value: b[2] * b[3],
        })
        .collect();
    let acc = evaluate(
        &Params::coco_bbox(),
        &images,
        &categories,
        &gts,
        &dts,
        |d, g| bb_iou(&dt_boxes[d], &gt_boxes[g]),
    );
    let want_p: Vec<f64> = f["precision"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let want_r: Vec<f64> = f["recall"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(acc.precision.len(), want_p.len());
    assert_eq!(acc.recall.len(), want_r.len());
    let p_diff = acc
        .precision
        .iter()
        .zip(&want_p)
        .filter(|(a, b)| a != b)
        .count();
    let r_diff = acc
        .recall
        .iter()
        .zip(&want_r)
        .filter(|(a, b)| a != b)
        .count();
    assert_eq!(
        (p_diff, r_diff),
        (0, 0),
        "entries differing from pycocotools: precision {p_diff}, recall {r_diff}"
    );
    // The fixture exercises the interesting cases: a category without ground truth (-1),
    // and both matched and unmatched detections.
    assert!(want_p.iter().any(|v| *v == -1.0) && want_p.iter().any(|v| *v > 0.0 && *v < 1.0));
}
