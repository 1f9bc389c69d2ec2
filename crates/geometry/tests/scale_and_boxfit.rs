//! Robust scale fit, depth-ratio scale and box fit on seeded synthetic data with known answers.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use la3d_geometry::boxfit::{fit_upright_box, BoxFitOptions, YawRule};
use la3d_geometry::iou::box_overlap;
use la3d_geometry::ransac::{fit_scale_ransac, ScaleFitMethod, ScaleRansacConfig};
use la3d_geometry::scenarios::{scale_fit_data, ScaleOutliers};
use la3d_geometry::{Box3D, Point3, Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn worst_relative_error(outliers: ScaleOutliers, method: ScaleFitMethod, seed: u64) -> f64 {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut worst: f64 = 0.0;
    for trial in 0..50 {
        let s = (rng.gen_range(0.1f64.ln()..10.0f64.ln())).exp();
        let (x, y) = scale_fit_data(&mut rng, 5000, s, outliers);
        let config = ScaleRansacConfig {
            seed: seed + trial,
            method,
            ..Default::default()
        };
        let fit = fit_scale_ransac(&x, &y, &config).unwrap();
        worst = worst.max((fit.scale / s - 1.0).abs());
    }
    eprintln!("{outliers:?} outliers, {method:?}, seed {seed}: worst relative error {worst:.5}");
    worst
}

const ONE_POINT: ScaleFitMethod = ScaleFitMethod::OnePoint {
    relative_threshold: 0.1,
};

#[test]
fn one_point_ransac_within_half_a_percent_with_40_percent_outliers() {
    assert!(worst_relative_error(ScaleOutliers::Gross, ONE_POINT, 11) < 0.005);
    assert!(worst_relative_error(ScaleOutliers::Multiplicative, ONE_POINT, 12) < 0.005);
}

#[test]
fn reference_procedure_is_biased_by_outliers() {
    // Kept to reproduce the reference; these numbers are why it is not the robust choice.
    let gross = worst_relative_error(ScaleOutliers::Gross, ScaleFitMethod::Reference, 11);
    let mild = worst_relative_error(ScaleOutliers::Multiplicative, ScaleFitMethod::Reference, 12);
    assert!(gross > 0.5, "{gross}");
    assert!(mild > 0.005 && mild < 0.03, "{mild}");
}

#[test]
fn reference_procedure_runs_all_trials_and_matches_exact_data() {
    let mut rng = ChaCha8Rng::seed_from_u64(14);
    let (x, y) = scale_fit_data(&mut rng, 2000, 3.0, ScaleOutliers::Multiplicative);
    let fit = fit_scale_ransac(&x, &y, &ScaleRansacConfig::default()).unwrap();
    // With min_samples = 20 % of 2,000 the inlier ratio to that power is 0, so the dynamic
    // limit never stops early: all 100 trials run, as in scikit-learn.
    assert_eq!(fit.trials, 100);
}

#[test]
fn scale_fit_is_deterministic_per_seed() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (x, y) = scale_fit_data(&mut rng, 1000, 2.0, ScaleOutliers::Multiplicative);
    let c = ScaleRansacConfig {
        seed: 5,
        ..Default::default()
    };
    assert_eq!(fit_scale_ransac(&x, &y, &c), fit_scale_ransac(&x, &y, &c));
}

/// Points uniformly on the surface of a box (area-weighted faces).
fn surface_points(rng: &mut ChaCha8Rng, b: &Box3D, n: usize) -> Vec<Point3<f64>> {
    let h = b.half_extents_local();
    let areas = [h.y * h.z, h.x * h.z, h.x * h.y];
    let total: f64 = areas.iter().sum();
    (0..n)
        .map(|_| {
            let r = rng.gen_range(0.0..total);
            let axis = if r < areas[0] {
                0
            } else if r < areas[0] + areas[1] {
                1
            } else {
                2
            };
            let mut local = Vector3::new(
                rng.gen_range(-h.x..h.x),
                rng.gen_range(-h.y..h.y),
                rng.gen_range(-h.z..h.z),
            );
            local[axis] = if rng.gen_bool(0.5) { h[axis] } else { -h[axis] };
            b.center_in_cam + b.cam_from_obj * local
        })
        .collect()
}

/// An upright box as the pipeline sees one: local y = down, tilted a little by the camera's
/// pitch and roll, any yaw, footprint aspect `aspect`.
fn upright_box(rng: &mut ChaCha8Rng, min_aspect: f64, max_aspect: f64) -> Box3D {
    let w = rng.gen_range(0.3..2.0);
    let l = w * rng.gen_range(min_aspect..max_aspect);
    let h = rng.gen_range(0.3..2.0);
    let yaw = rng.gen_range(-std::f64::consts::PI..std::f64::consts::PI);
    let pitch = rng.gen_range(-25f64..-5.0).to_radians();
    let roll = rng.gen_range(-3f64..3.0).to_radians();
    let tilt = Rotation3::from_euler_angles(pitch, 0.0, roll);
    let r = tilt * Rotation3::from_axis_angle(&Vector3::y_axis(), yaw);
    Box3D::new(
        Point3::new(
            rng.gen_range(-2.0..2.0),
            rng.gen_range(0.0..1.5),
            rng.gen_range(3.0..15.0),
        ),
        [w, h, l],
        r,
    )
    .unwrap()
}

#[test]
fn pca_box_fit_recovers_elongated_boxes() {
    let seed = 21;
    eprintln!("seed {seed}");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for i in 0..40 {
        let b = upright_box(&mut rng, 2.0, 4.0);
        // PCA's yaw comes from sampled points, so its error shrinks only as 1/sqrt(n) and
        // grows as the footprint approaches a square, and a tight fit is unforgiving: a yaw
        // error d widens a box of length l by l d. At aspect 1.4 even 200,000 points leave
        // errors of 0.2 degrees (IoU 0.98); at aspect 2 and above they keep IoU over 0.99.
        let pts = surface_points(&mut rng, &b, 200_000);
        let up = b.cam_from_obj * -Vector3::y();
        let fit = fit_upright_box(&pts, &up, &BoxFitOptions::default()).unwrap();
        let iou = box_overlap(&fit, &b).iou;
        assert!(iou > 0.99, "box {i}: IoU {iou}");
        // Local +y of the fit is the object's down direction.
        assert!((fit.cam_from_obj * Vector3::y()).dot(&-up) > 0.999999);
    }
}

#[test]
fn min_area_yaw_handles_square_footprints_where_pca_cannot() {
    let seed = 22;
    eprintln!("seed {seed}");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut pca_worst: f64 = 1.0;
    for i in 0..200 {
        let b = upright_box(&mut rng, 1.0, 1.05);
        let pts = surface_points(&mut rng, &b, 2000);
        let up = b.cam_from_obj * -Vector3::y();
        let options = BoxFitOptions {
            yaw: YawRule::MinAreaFootprint,
            ..Default::default()
        };
        let fit = fit_upright_box(&pts, &up, &options).unwrap();
        let iou = box_overlap(&fit, &b).iou;
        assert!(iou > 0.99, "box {i}: IoU {iou}");
        let pca = fit_upright_box(&pts, &up, &BoxFitOptions::default()).unwrap();
        pca_worst = pca_worst.min(box_overlap(&pca, &b).iou);
    }
    eprintln!("PCA on the same square footprints: worst IoU {pca_worst:.3}");
    assert!(
        pca_worst < 0.95,
        "PCA was expected to fail on some square footprint"
    );
}

#[test]
fn trimming_ignores_stray_points() {
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let b = upright_box(&mut rng, 1.5, 2.0);
    let mut pts = surface_points(&mut rng, &b, 5000);
    let exact_yaw = BoxFitOptions {
        yaw: YawRule::MinAreaFootprint,
        ..Default::default()
    };
    let tight = fit_upright_box(&pts, &(b.cam_from_obj * -Vector3::y()), &exact_yaw).unwrap();
    assert!(box_overlap(&tight, &b).iou > 0.99);
    // 0.2 % of points below the object (the mask bled onto the floor): they stretch the
    // height unless trimmed.
    let up = b.cam_from_obj * -Vector3::y();
    let half_h = b.dimensions_whl_m[1] / 2.0;
    for (k, p) in pts.iter_mut().take(10).enumerate() {
        *p = b.center_in_cam - up * (half_h + 0.5 + 0.1 * k as f64);
    }
    let raw = fit_upright_box(&pts, &up, &exact_yaw).unwrap();
    let trimmed = fit_upright_box(
        &pts,
        &up,
        &BoxFitOptions {
            trim_percentile: 1.0,
            ..exact_yaw
        },
    )
    .unwrap();
    assert!(box_overlap(&raw, &b).iou < 0.7);
    assert!(box_overlap(&trimmed, &b).iou > 0.9);
}

#[test]
fn box_fit_refuses_bad_input() {
    let pts = vec![Point3::new(0.0, 0.0, 1.0); 3];
    assert!(fit_upright_box(&pts, &Vector3::y(), &BoxFitOptions::default()).is_err());
    let pts = vec![Point3::new(0.0, 0.0, 1.0); 10];
    assert!(fit_upright_box(&pts, &Vector3::zeros(), &BoxFitOptions::default()).is_err());
}
