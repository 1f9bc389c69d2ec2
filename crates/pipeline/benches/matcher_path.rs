//! The matcher path's geometry per object (renders at 8 azimuths and the re-render, lifting,
//! both PnP passes, metric scale, the box), without the matcher's own time, on the test
//! kit's cuboid at 12 poses. Prints a table:
//!
//!     cargo bench -p la3d-pipeline --bench matcher_path
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::sync::Arc;

use la3d_geometry::Vector3;
use la3d_models::Models;
use la3d_pipeline::jobs::{ObjectOutcome, Sources};
use la3d_pipeline::PipelineConfig;
use la3d_testkit::cuboid::{
    cuboid_pose, label_cuboid, write_cuboid_scene, ColourMatcher, CuboidMesh, FixedElevation,
};

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn main() {
    let dir = la3d_testkit::temp_dir("bench-matcher");
    let sources = Sources {
        artifacts: Some(dir.join("artifacts")),
        images: Some(dir.join("images")),
        scene_cache: None,
        models: Models {
            elevation: Some(Arc::new(FixedElevation(15.0))),
            image_to_3d: Some(Arc::new(CuboidMesh::new(0.5, Vector3::zeros()))),
            matcher: Some(Arc::new(ColourMatcher::default())),
            ..Models::default()
        },
    };
    let config = PipelineConfig::default();
    let (mut pose, mut scale, mut fit, mut total, mut models) =
        (vec![], vec![], vec![], vec![], vec![]);
    for k in 0..12 {
        let yaw = 17.0 + 30.0 * k as f64;
        let center = Vector3::new(-0.5 + 0.1 * k as f64, 0.3, 4.5 + 0.25 * k as f64);
        let (coco, _) = write_cuboid_scene(&dir, &cuboid_pose(yaw, 15.0, center));
        let outcome = label_cuboid(&sources, &coco, &config);
        let ObjectOutcome::Labelled { annotation } = outcome else {
            panic!("yaw {yaw}: {outcome:?}")
        };
        let d = annotation.diagnostics.unwrap_or_default();
        let t = |k: &str| d["stage_ms"][k].as_f64().unwrap_or(f64::NAN);
        pose.push(t("pose"));
        scale.push(t("scale"));
        fit.push(t("box_fit"));
        total.push(t("pose") + t("scale") + t("box_fit"));
        models.push(d["model_ms"].as_f64().unwrap_or(f64::NAN));
    }
    println!("matcher path, 12 objects, one thread (ms)");
    println!("{:<34} {:>8} {:>8} {:>8}", "stage", "p50", "p90", "max");
    for (name, v) in [
        ("pose (9 renders, lifting, 2x PnP)", &mut pose),
        ("metric scale", &mut scale),
        ("box fit", &mut fit),
        ("geometry total", &mut total),
        ("model calls (crop, SR, matcher)", &mut models),
    ] {
        let (a, b, c) = (percentile(v, 0.5), percentile(v, 0.9), percentile(v, 1.0));
        println!("{name:<34} {a:>8.1} {b:>8.1} {c:>8.1}");
    }
    std::fs::remove_dir_all(&dir).ok();
}
