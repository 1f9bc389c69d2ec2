//! The geometry core against the outside references in `testdata/`.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use common::{corners, load_json, opt_f64, point};
use la3d_geometry::iou::{box3d_overlap, iou_omni3d, IouError};
use la3d_geometry::{Box3D, Matrix3, Rotation3};

#[test]
fn every_pytorch3d_iou_case() {
    let data = load_json("iou_box3d_cases.json");
    let cases = data["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 44);
    let mut checked = 0;
    for case in cases {
        let name = case["name"].as_str().unwrap();
        let (a, b) = (corners(&case["box1"]), corners(&case["box2"]));
        if let Some(expected) = case["expect_error"].as_str() {
            for (x, y) in [(a, b), (b, a)] {
                let err = box3d_overlap(&x, &y).expect_err(name);
                let matches = match err {
                    IouError::NotCoplanar { .. } => expected.contains("not coplanar"),
                    IouError::ZeroArea { .. } => expected.contains("zero areas"),
                    IouError::NonFinite { .. } => false,
                };
                assert!(matches, "{name}: expected '{expected}', got {err}");
            }
            checked += 1;
            continue;
        }
        for (x, y) in [(a, b), (b, a)] {
            let o = box3d_overlap(&x, &y).unwrap_or_else(|e| panic!("{name}: {e}"));
            if let (Some(iou), Some(tol)) = (opt_f64(case, "iou"), opt_f64(case, "atol_iou")) {
                assert!(
                    (o.iou - iou).abs() <= tol,
                    "{name}: iou {} vs {iou} (tol {tol})",
                    o.iou
                );
            }
            if let (Some(vol), Some(tol)) = (opt_f64(case, "vol"), opt_f64(case, "atol_vol")) {
                assert!(
                    (o.intersection - vol).abs() <= tol,
                    "{name}: vol {} vs {vol} (tol {tol})",
                    o.intersection
                );
            }
            // The independent float64 computation is a far tighter check than PyTorch3D's
            // float32 tolerances. Where faces are not quite planar (float32 data) the exact
            // volume depends on how each face's plane is chosen, so the tolerance grows with
            // the planarity residual.
            let residual = opt_f64(case, "box1_coplanar_resid_max")
                .unwrap_or(0.0)
                .max(opt_f64(case, "box2_coplanar_resid_max").unwrap_or(0.0));
            // A face moved by the residual changes a volume by about residual x area.
            let area_scale = o.volume_first.max(o.volume_second).powf(2.0 / 3.0);
            let smallest = o
                .volume_first
                .min(o.volume_second)
                .min(o.intersection.max(1e-12));
            // 2e-6: for t18 / t19 (parallelepipeds ~100 m from the origin) the file's f64
            // values differ by 1e-6 from an exact half-space intersection (Qhull), which
            // la3d matches to 1e-12; everywhere else the agreement is 1e-9 or better.
            if let Some(r) = opt_f64(case, "ref_f64_iou") {
                let tol = 2e-6 + residual * area_scale / smallest;
                assert!(
                    (o.iou - r).abs() <= tol,
                    "{name}: iou {} vs f64 reference {r}",
                    o.iou
                );
            }
            if let Some(r) = opt_f64(case, "ref_f64_vol") {
                assert!(
                    (o.intersection - r).abs() <= 2e-6 * r.max(1.0) + residual * area_scale,
                    "{name}: vol {} vs f64 reference {r}",
                    o.intersection
                );
            }
            // The lenient evaluator mode agrees on valid boxes.
            assert_eq!(iou_omni3d(&x, &y), o.iou, "{name}");
        }
        checked += 1;
    }
    assert_eq!(checked, 44);
}

#[test]
fn known_pytorch3d_bugs_get_the_independent_values() {
    let data = load_json("iou_box3d_cases.json");
    let cases = data["known_issue_cases"].as_array().unwrap();
    assert_eq!(cases.len(), 2);
    for case in cases {
        let name = case["name"].as_str().unwrap();
        let (a, b) = (corners(&case["box1"]), corners(&case["box2"]));
        let expected = opt_f64(case, "ref_f64_iou").unwrap();
        let wrong = opt_f64(case, "pytorch3d_reported_iou").unwrap();
        for (x, y) in [(a, b), (b, a)] {
            let o = box3d_overlap(&x, &y).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert!(
                (o.iou - expected).abs() < 1e-9,
                "{name}: {} vs {expected}",
                o.iou
            );
            assert!(
                (o.iou - wrong).abs() > 0.05,
                "{name}: matches PyTorch3D's wrong value"
            );
            let vol = opt_f64(case, "ref_f64_vol").unwrap();
            assert!((o.intersection - vol).abs() < 1e-9 * vol, "{name}");
            let v1 = opt_f64(case, "ref_f64_vol1").unwrap();
            assert!(
                (o.volume_first + o.volume_second - v1 - opt_f64(case, "ref_f64_vol2").unwrap())
                    .abs()
                    < 1e-8 * v1
            );
        }
    }
}

fn matrix(v: &serde_json::Value) -> Matrix3<f64> {
    let rows = v.as_array().unwrap();
    Matrix3::from_fn(|r, c| rows[r][c].as_f64().unwrap())
}

#[test]
fn cuboid_conversions_reproduce_real_annotations() {
    let data = load_json("cuboid_conversion_cases.json");
    for case in data["cases"].as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let (center, dims, r, stored, tol) = if let Some(xyzwhl) = case.get("box3d_XYZWHL") {
            let v: Vec<f64> = xyzwhl
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect();
            (
                la3d_geometry::Point3::new(v[0], v[1], v[2]),
                [v[3], v[4], v[5]],
                matrix(&case["R"]),
                corners(&case["bbox3D_cam"]),
                // The stored corners are float32.
                5e-6,
            )
        } else {
            let ann = &case["annotation"];
            let d: Vec<f64> = ann["dimensions"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect();
            (
                point(&ann["center_cam"]),
                [d[0], d[1], d[2]],
                matrix(&ann["R_cam"]),
                corners(&ann["bbox3D_cam"]),
                5e-7,
            )
        };
        let rotation = Rotation3::from_matrix_unchecked(r);
        let b = Box3D::new(center, dims, rotation).unwrap();
        for (k, (got, want)) in b.corners().iter().zip(&stored).enumerate() {
            assert!(
                (got - want).norm() < tol,
                "{name} corner {k}: {got} vs {want}"
            );
        }
        // And back: corners to centre, dimensions and rotation.
        let back = Box3D::from_corners(&stored, 1e-4).unwrap();
        assert!((back.center_in_cam - center).norm() < tol, "{name} centre");
        for (got, want) in back.dimensions_whl_m.iter().zip(&dims) {
            assert!(
                (got - want).abs() < 2.0 * tol,
                "{name} dims {got} vs {want}"
            );
        }
        assert!(
            (back.cam_from_obj.matrix() - r).abs().max() < 1e-5,
            "{name} rotation"
        );
        if let Some(identity) = case.get("bbox3D_cam_with_identity_R") {
            let b = Box3D::new(center, dims, Rotation3::identity()).unwrap();
            for (got, want) in b.corners().iter().zip(&corners(identity)) {
                assert!((got - want).norm() < tol, "{name} identity corner");
            }
        }
    }
}

/// Against Qhull's half-space intersection (fixture made by scripts/fixtures/iou_qhull.py):
/// the shared cases by name, plus seeded random pairs, some 10 km from the origin.
#[test]
fn agrees_with_qhull_half_space_intersection() {
    let fixture_path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/iou_qhull.json");
    let fixture: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture_path).unwrap()).unwrap();
    let shared = load_json("iou_box3d_cases.json");
    let by_name = |name: &str| {
        shared["cases"]
            .as_array()
            .unwrap()
            .iter()
            .chain(shared["known_issue_cases"].as_array().unwrap())
            .find(|c| c["name"] == name)
            .cloned()
            .unwrap_or_else(|| panic!("{name} not in the shared cases"))
    };
    let pairs = fixture["pairs"].as_array().unwrap();
    assert!(pairs.len() >= 140);
    for p in pairs {
        let name = p["name"].as_str().unwrap();
        let source = if p.get("box1").is_some() {
            p.clone()
        } else {
            by_name(name)
        };
        let (a, b) = (corners(&source["box1"]), corners(&source["box2"]));
        let o = la3d_geometry::iou::overlap_unchecked(&a, &b);
        let want = opt_f64(p, "qhull_vol").unwrap();
        let scale = opt_f64(p, "qhull_vol1")
            .unwrap()
            .max(opt_f64(p, "qhull_vol2").unwrap());
        // Float32 inputs with faces non-planar by up to 8e-5 m make the exact value depend
        // on the plane fit; elsewhere the two agree to rounding.
        let residual = opt_f64(&source, "box1_coplanar_resid_max")
            .unwrap_or(0.0)
            .max(opt_f64(&source, "box2_coplanar_resid_max").unwrap_or(0.0));
        let tol = 1e-9 * scale + residual * scale.powf(2.0 / 3.0);
        assert!(
            (o.intersection - want).abs() <= tol,
            "{name}: {} vs Qhull {want}",
            o.intersection
        );
        assert!(
            (o.volume_first - opt_f64(p, "qhull_vol1").unwrap()).abs() <= tol,
            "{name} volume"
        );
    }
}
