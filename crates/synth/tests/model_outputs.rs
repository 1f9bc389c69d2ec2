//! The simulated model outputs have the errors their profile promises, and no others.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use common::run;
use la3d_formats::coco3d::parse_coco3d;
use la3d_formats::npy::read_npy;
use la3d_geometry::frames::similarity;
use la3d_geometry::{Matrix3, PinholeCamera, Point3, Rotation3, Vector3};
use la3d_synth::Profile;
use serde_json::Value;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn sim(v: &Value) -> la3d_geometry::Similarity3 {
    let r = Matrix3::from_fn(|i, j| v["R"][i][j].as_f64().unwrap());
    let t = Vector3::new(
        v["t"][0].as_f64().unwrap(),
        v["t"][1].as_f64().unwrap(),
        v["t"][2].as_f64().unwrap(),
    );
    similarity(
        v["scale"].as_f64().unwrap(),
        Rotation3::from_matrix_unchecked(r),
        t,
    )
}

#[test]
fn realistic_depth_and_intrinsics_errors_have_their_sizes() {
    let files = run(6, 11, Profile::Realistic);
    let truth: Value = serde_json::from_slice(&files["synth_truth.json"]).unwrap();
    let gt = parse_coco3d("gt", &files["coco3d_gt.json"]).unwrap();
    let clean = run(6, 11, Profile::Clean);
    for (k, t) in truth["images"].as_array().unwrap().iter().enumerate() {
        let stem = format!("{:06}", k + 1);
        assert!(
            !files.contains_key(&format!("artifacts/{stem}/depth_map.npy")),
            "only clean writes aligned depth"
        );
        let depth = read_npy(&clean[&format!("artifacts/{stem}/depth_map.npy")])
            .unwrap()
            .data;
        let metric = read_npy(&files[&format!("artifacts/{stem}/metric_depth.npy")])
            .unwrap()
            .data;
        let relative = read_npy(&files[&format!("artifacts/{stem}/relative_depth.npy")])
            .unwrap()
            .data;
        let (mut m_ratio, mut r_ratio) = (Vec::new(), Vec::new());
        for i in 0..depth.len() {
            if depth[i].is_finite() && metric[i].is_finite() {
                m_ratio.push(metric[i] / depth[i]);
                r_ratio.push(relative[i] / depth[i]);
            }
        }
        let ms = t["metric_depth_scale"].as_f64().unwrap();
        let rs = t["relative_depth_scale"].as_f64().unwrap();
        assert!(
            (0.85..=1.15).contains(&ms) && (0.1..=10.0).contains(&rs),
            "{ms} {rs}"
        );
        assert!(
            (median(m_ratio.clone()) / ms - 1.0).abs() < 0.01,
            "image {k}: metric scale"
        );
        assert!(
            (median(r_ratio.clone()) / rs - 1.0).abs() < 0.03,
            "image {k}: relative scale"
        );
        // Per-pixel metric noise of 5 %: the spread of the ratio (robust, so edge bands do
        // not count) is 5 % of the scale.
        let mad = median(m_ratio.iter().map(|r| (r / ms - 1.0).abs()).collect());
        let sigma = 1.4826 * mad;
        assert!(
            (0.04..0.06).contains(&sigma),
            "image {k}: metric noise {sigma}"
        );
        let params: Value =
            serde_json::from_slice(&files[&format!("artifacts/{stem}/cam_params.json")]).unwrap();
        let f_given = params["K"][0][0].as_f64().unwrap();
        let f_true = gt.images[k].k[0][0];
        assert!((f_given / f_true - t["focal_scale"].as_f64().unwrap()).abs() < 1e-12);
        assert!((f_given / f_true - 1.0).abs() <= 0.05);
    }
}

#[test]
fn matches_reproject_as_promised() {
    for (profile, noise, outlier_fraction) in [
        (Profile::Clean, 0.0, 0.0),
        (Profile::Realistic, 1.5, 0.3),
        (Profile::Hard, 3.0, 0.5),
    ] {
        let files = run(5, 12, profile);
        let truth: Value = serde_json::from_slice(&files["synth_truth.json"]).unwrap();
        let gt = parse_coco3d("gt", &files["coco3d_gt.json"]).unwrap();
        let (mut residuals, mut outliers, mut total, mut elevation_errors) =
            (Vec::new(), 0usize, 0usize, Vec::new());
        for (k, t) in truth["images"].as_array().unwrap().iter().enumerate() {
            let cam =
                PinholeCamera::from_k(gt.images[k].k, gt.images[k].width, gt.images[k].height)
                    .unwrap();
            for o in t["objects"].as_array().unwrap() {
                let id = o["annotation_id"].as_u64().unwrap();
                let m =
                    read_npy(&files[&format!("artifacts/{:06}/objects/{id}.matches.npy", k + 1)])
                        .unwrap();
                assert_eq!(m.shape, vec![300, 5]);
                let cam_from_canonical = sim(&o["cam_from_canonical"]);
                let center = Vector3::new(
                    o["renorm_center"][0].as_f64().unwrap(),
                    o["renorm_center"][1].as_f64().unwrap(),
                    o["renorm_center"][2].as_f64().unwrap(),
                );
                let scale = o["renorm_scale"].as_f64().unwrap();
                let axis = o["stretch_axis"].as_u64().unwrap() as usize;
                let stretch = o["stretch"].as_f64().unwrap();
                let n_out = o["outliers"].as_u64().unwrap() as usize;
                outliers += n_out;
                total += 300;
                for (row, r) in m.data.chunks_exact(5).enumerate().skip(n_out) {
                    let _ = row;
                    let mut c = Point3::from(Vector3::new(r[2], r[3], r[4]) * scale + center);
                    c[axis] /= stretch;
                    let px = cam.project(&(cam_from_canonical * c)).unwrap();
                    residuals.push(((px.x - r[0]).powi(2) + (px.y - r[1]).powi(2)).sqrt());
                }
                elevation_errors.push(
                    (o["elevation_estimate_deg"].as_f64().unwrap()
                        - o["elevation_true_deg"].as_f64().unwrap())
                    .abs(),
                );
            }
        }
        let frac = outliers as f64 / total as f64;
        assert!(
            (frac - outlier_fraction).abs() < 0.01,
            "{profile:?}: outliers {frac}"
        );
        let med = median(residuals);
        // For 2D Gaussian noise the median distance is 1.177 sigma.
        if noise == 0.0 {
            assert!(med < 0.01, "{profile:?}: median residual {med}");
        } else {
            assert!(
                (med / (1.177 * noise) - 1.0).abs() < 0.2,
                "{profile:?}: median residual {med}"
            );
        }
        let elev = median(elevation_errors);
        if profile == Profile::Clean {
            assert!(elev < 1e-9);
        } else {
            assert!(elev > 0.0 && elev < 3.0 * if profile == Profile::Hard { 10.0 } else { 5.0 });
        }
    }
}
