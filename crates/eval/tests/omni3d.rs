//! Omni3D's 3D protocol on synthetic ground truth with known answers.

use la3d_eval::omni3d::{evaluate_3d, ground_truth, CategorySet, IgnoreRules, Options};
use la3d_eval::scenarios;
use la3d_formats::coco3d::{Omni3dPrediction, Predictions};

fn perfect(gt: &la3d_formats::coco3d::Coco3dFile) -> Vec<Omni3dPrediction> {
    gt.annotations
        .iter()
        .map(|a| scenarios::prediction_from_annotation(a, 0.9))
        .collect()
}

#[test]
fn perfect_predictions_score_100() {
    let gt = scenarios::ground_truth(30, 4, 6, 1);
    let (r, per_object) = evaluate_3d(&gt, &Predictions::List(perfect(&gt)), &Options::default());
    let s = &r.summary;
    assert_eq!(
        (s.AP, s.AP15, s.AP50, s.AR100, s.AR3D),
        (100.0, 100.0, 100.0, 100.0, 100.0),
        "{s:?}"
    );
    assert!(per_object.iter().all(|o| (o.iou3d - 1.0).abs() < 1e-9));
    assert!(r
        .categories
        .iter()
        .all(|c| c.ground_truth == 0 || c.ap3d == 100.0));
}

#[test]
fn noisier_predictions_score_lower_and_far_objects_worse() {
    let gt = scenarios::ground_truth(200, 5, 6, 2);
    let good = evaluate_3d(
        &gt,
        &scenarios::predictions(&gt, 3, 0.05, 3),
        &Options::default(),
    )
    .0
    .summary;
    let bad = evaluate_3d(
        &gt,
        &scenarios::predictions(&gt, 3, 0.3, 3),
        &Options::default(),
    )
    .0
    .summary;
    assert!(good.AP > bad.AP + 10.0, "{} vs {}", good.AP, bad.AP);
    assert!(good.AP15 >= good.AP50);
    assert!(good.AR1 <= good.AR10 && good.AR10 <= good.AR100);
    for v in [good.AP_near, good.AP_medium, good.AP_far] {
        assert!((0.0..=100.0).contains(&v));
    }
}

type Mutation = Box<dyn Fn(&mut la3d_formats::coco3d::Annotation)>;

#[test]
fn every_ignore_rule_ignores() {
    let gt = scenarios::ground_truth(1, 20, 1, 4);
    let rules = IgnoreRules::default();
    let counted = ground_truth(&gt, &rules);
    let base = gt
        .annotations
        .iter()
        .zip(&counted)
        .find(|(_, g)| !g.ignore)
        .map(|(a, _)| a)
        .expect("some synthetic box counts");
    let mutations: Vec<(&str, Mutation)> = vec![
        ("behind_camera", Box::new(|a| a.behind_camera = true)),
        ("valid3D", Box::new(|a| a.valid3D = false)),
        (
            "dimensions",
            Box::new(|a| a.dimensions = Some([0.0, 1.0, 1.0])),
        ),
        ("lidar_pts", Box::new(|a| a.lidar_pts = 0)),
        ("segmentation_pts", Box::new(|a| a.segmentation_pts = 0)),
        ("depth_error", Box::new(|a| a.depth_error = 0.6)),
        (
            "too short",
            Box::new(|a| a.bbox2D_trunc = [10.0, 10.0, 50.0, 10.0 + 0.0625 * 480.0]),
        ),
        (
            "too tall",
            Box::new(|a| a.bbox2D_trunc = [10.0, -400.0, 50.0, 1.5 * 480.0 - 400.0]),
        ),
        ("truncation", Box::new(|a| a.truncation = 0.34)),
        ("visibility", Box::new(|a| a.visibility = 0.33)),
        (
            "dontcare",
            Box::new(|a| a.category_name = "dontcare".into()),
        ),
    ];
    let mut file = gt.clone();
    file.annotations = vec![base.clone()];
    assert!(
        !ground_truth(&file, &rules)[0].ignore,
        "the unmodified box must count"
    );
    for (name, mutate) in &mutations {
        let mut a = base.clone();
        mutate(&mut a);
        file.annotations = vec![a];
        assert!(
            ground_truth(&file, &rules)[0].ignore,
            "{name} did not make the box ignored"
        );
    }
    // -1 means unknown and is not a reason to ignore.
    let mut a = base.clone();
    a.lidar_pts = -1;
    a.visibility = -1.0;
    a.truncation = -1.0;
    file.annotations = vec![a];
    assert!(!ground_truth(&file, &rules)[0].ignore);
}

#[test]
fn coco3d_category_set_leaves_out_ten() {
    let gt = scenarios::ground_truth(20, 6, 80, 5);
    let pred = Predictions::List(perfect(&gt));
    let all = evaluate_3d(&gt, &pred, &Options::default()).0;
    let coco3d = evaluate_3d(
        &gt,
        &pred,
        &Options {
            categories: CategorySet::Coco3d,
            ..Default::default()
        },
    )
    .0;
    assert_eq!(all.categories.len(), 80);
    assert_eq!(coco3d.categories.len(), 70);
    assert!(!coco3d
        .categories
        .iter()
        .any(|c| c.name == "hot dog" || c.name == "toothbrush"));
}

#[test]
fn relative_mode_recovers_a_global_scale_per_image() {
    let gt = scenarios::ground_truth(40, 3, 5, 6);
    // Predictions with the right layout at half the metric scale.
    let mut half = perfect(&gt);
    for p in &mut half {
        p.bbox3D = p.bbox3D.map(|c| c.map(|v| v * 0.5));
        p.depth = None;
    }
    let pred = Predictions::List(half);
    let metric = evaluate_3d(&gt, &pred, &Options::default()).0;
    let (relative, _) = evaluate_3d(
        &gt,
        &pred,
        &Options {
            relative: true,
            ..Default::default()
        },
    );
    let rel = relative.relative.as_ref().unwrap();
    assert!((rel.mean_scale - 2.0).abs() < 1e-9, "{}", rel.mean_scale);
    assert_eq!(rel.images_with_pairs, 40);
    assert!(metric.summary.AP < 20.0);
    // The depth-range split uses the unscaled depth, so only the "all" numbers reach 100.
    assert_eq!(relative.summary.AP15, 100.0);
    assert_eq!(relative.summary.AR100, 100.0);
}

#[test]
fn the_relative_scale_scan_steps_by_its_setting() {
    let gt = scenarios::ground_truth(10, 3, 5, 8);
    // The right layout, 4 % too small: the default scan (0.1, 0.2, ...) keeps s = 1 and a
    // 4 % error, a scan by 0.01 finds s = 1.04.
    let mut small = perfect(&gt);
    for p in &mut small {
        p.bbox3D = p.bbox3D.map(|c| c.map(|v| v / 1.04));
    }
    let pred = Predictions::List(small);
    let scored = |step: f64| {
        evaluate_3d(
            &gt,
            &pred,
            &Options {
                relative: true,
                relative_scale_step: step,
                ..Default::default()
            },
        )
        .0
    };
    let coarse = scored(0.1);
    let fine = scored(0.01);
    assert_eq!(coarse.relative.as_ref().unwrap().mean_scale, 1.0);
    let fine_scale = fine.relative.as_ref().unwrap().mean_scale;
    assert!((fine_scale - 1.04).abs() < 1e-9, "{fine_scale}");
    assert_eq!(fine.summary.AP15, 100.0);
    assert!(
        coarse.summary.AP50 < fine.summary.AP50,
        "{} vs {}",
        coarse.summary.AP50,
        fine.summary.AP50
    );
}

#[test]
fn per_category_rows_carry_ap_at_25_and_50() {
    let gt = scenarios::ground_truth(20, 4, 5, 9);
    // Each box moved by half its width along its own width axis (local z, formats.md):
    // IoU (1 - 1/2) / (1 + 1/2) = 1/3, a hit at 0.25 and a miss at 0.5.
    let mut shifted = perfect(&gt);
    for (p, a) in shifted.iter_mut().zip(&gt.annotations) {
        let (r, d) = (a.R_cam.unwrap(), a.dimensions.unwrap());
        let shift = [0, 1, 2].map(|i| 0.5 * d[0] * r[i][2]);
        p.bbox3D = p.bbox3D.map(|c| [0, 1, 2].map(|i| c[i] + shift[i]));
        p.center_cam = p.center_cam.map(|c| [0, 1, 2].map(|i| c[i] + shift[i]));
    }
    let (report, per_object) = evaluate_3d(&gt, &Predictions::List(shifted), &Options::default());
    for o in &per_object {
        assert!((o.iou3d - 1.0 / 3.0).abs() < 1e-6, "{o:?}");
    }
    let scored: Vec<_> = report
        .categories
        .iter()
        .filter(|c| c.ground_truth > 0)
        .collect();
    assert!(!scored.is_empty());
    for c in scored {
        assert_eq!((c.ap25, c.ap50), (100.0, 0.0), "{}", c.name);
    }
}

/// The 2D box rule on boxes whose truncated and projected (or tight) 2D boxes differ:
/// Omni3D's height rule measures `bbox2D_trunc`, and the relative metric pairs by the
/// ground truth's `bbox2D_trunc` as the authors' `compute_optimal_scale` does; la3d's
/// earlier rule (projected height, tight pairing) stays behind `GroundTruthBox2d::Projected`.
#[test]
fn the_truncated_2d_box_decides_the_height_rule_and_the_relative_pairs() {
    use la3d_eval::omni3d::GroundTruthBox2d;
    let projected = IgnoreRules {
        box_2d: GroundTruthBox2d::Projected,
        ..IgnoreRules::default()
    };
    // Height: a box 200 px tall as projected, 20 px after the cut to the image.
    let mut gt = scenarios::ground_truth(1, 20, 1, 4);
    let base = ground_truth(&gt, &IgnoreRules::default())
        .iter()
        .position(|g| !g.ignore)
        .unwrap();
    let mut a = gt.annotations[base].clone();
    a.bbox2D_proj = [100.0, 300.0, 200.0, 500.0];
    a.bbox2D_tight = a.bbox2D_proj;
    a.bbox2D_trunc = [100.0, 300.0, 200.0, 320.0];
    gt.annotations = vec![a];
    assert!(ground_truth(&gt, &IgnoreRules::default())[0].ignore);
    assert!(!ground_truth(&gt, &projected)[0].ignore);

    // Pairs: predictions at half scale whose 2D boxes are the truncated ones; the tight
    // boxes are elsewhere. Pairing by the truncated box finds the scale of 2.
    let mut gt = scenarios::ground_truth(10, 3, 2, 6);
    let mut half = perfect(&gt);
    for (p, a) in half.iter_mut().zip(gt.annotations.iter_mut()) {
        p.bbox3D = p.bbox3D.map(|c| c.map(|v| v * 0.5));
        a.bbox2D_trunc = a.bbox2D_proj;
        let [x0, y0, x1, y1] = a.bbox2D_proj;
        let w = x1 - x0;
        a.bbox2D_tight = [x0 + 0.6 * w, y0, x1 + 0.6 * w, y1];
    }
    let pred = Predictions::List(half);
    let relative = |rules: IgnoreRules| {
        evaluate_3d(
            &gt,
            &pred,
            &Options {
                relative: true,
                rules,
                ..Default::default()
            },
        )
        .0
        .relative
        .unwrap()
    };
    let omni3d = relative(IgnoreRules::default());
    assert!(
        (omni3d.mean_scale - 2.0).abs() < 1e-9,
        "{}",
        omni3d.mean_scale
    );
    let earlier = relative(projected);
    assert_eq!(earlier.images_with_pairs, 0);
    assert_eq!(earlier.mean_scale, 1.0);
}
