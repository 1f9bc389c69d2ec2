//! The pipeline on the synthetic world, whose truth it never sees.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::collections::HashMap;
use std::path::Path;

use la3d_formats::coco::parse_instances;
use la3d_formats::coco3d::{corners_of, parse_coco3d};
use la3d_formats::selection::SelectionRules;
use la3d_geometry::iou::iou_omni3d;
use la3d_geometry::{DepthMap, PinholeCamera};
use la3d_models::RelativeKind;
use la3d_pipeline::jobs::{image_stem, load_scene, run_scene, DepthSource};
use la3d_pipeline::run::label_dataset;
use la3d_pipeline::{scene_stage, PipelineConfig};
use la3d_synth::Profile;

fn synth(dir: &Path, images: usize, seed: u64, profile: Profile) {
    la3d_testkit::synth_into(dir, images, seed, profile);
}

/// Per labelled object, its 3D IoU with its own ground truth (joined by COCO id) and its
/// score.
fn own_ious_and_scores(
    dir: &Path,
    config: &PipelineConfig,
) -> (Vec<(f64, f64)>, la3d_pipeline::run::RunReport) {
    let (triples, report) = ious_and_both_scores(dir, config);
    (
        triples.into_iter().map(|(i, s, _)| (i, s)).collect(),
        report,
    )
}

/// Per labelled object: its 3D IoU with its own ground truth, its score (the box's own)
/// and its dataset score.
fn ious_and_both_scores(
    dir: &Path,
    config: &PipelineConfig,
) -> (Vec<(f64, f64, f64)>, la3d_pipeline::run::RunReport) {
    let coco = parse_instances(
        "instances.json",
        &std::fs::read(dir.join("instances.json")).unwrap(),
    )
    .unwrap();
    let (labels, report) = label_dataset(
        &coco,
        &la3d_pipeline::jobs::Sources::artifacts(&dir.join("artifacts")),
        &SelectionRules::default(),
        config,
    );
    let gt = parse_coco3d("gt", &std::fs::read(dir.join("coco3d_gt.json")).unwrap()).unwrap();
    let by_coco: HashMap<u64, _> = gt
        .annotations
        .iter()
        .map(|a| (a.coco_annotation_id.unwrap(), a))
        .collect();
    let pairs = labels
        .annotations
        .iter()
        .map(|a| {
            let g = by_coco[&a.coco_annotation_id.unwrap()];
            (
                iou_omni3d(&corners_of(&a.bbox3D_cam), &corners_of(&g.bbox3D_cam)),
                a.score.unwrap(),
                la3d_pipeline::dataset_score::of(a).unwrap(),
            )
        })
        .collect();
    (pairs, report)
}

fn own_ious(dir: &Path, config: &PipelineConfig) -> (Vec<f64>, la3d_pipeline::run::RunReport) {
    let (pairs, report) = own_ious_and_scores(dir, config);
    (pairs.into_iter().map(|(iou, _)| iou).collect(), report)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

#[test]
fn clean_world_every_object_gets_a_box_or_a_reason_and_boxes_are_right() {
    let dir = std::env::temp_dir().join(format!("la3d-pipeline-clean-{}", std::process::id()));
    synth(&dir, 24, 21, Profile::Clean);
    let (pca, report) = own_ious(&dir, &PipelineConfig::default());
    assert_eq!(
        report.boxes + report.unlabelled.len(),
        report.objects,
        "an object vanished"
    );
    assert!(
        report.boxes >= 20 && report.boxes == report.selected,
        "{report:?}"
    );
    let (min_area, _) = own_ious(
        &dir,
        &PipelineConfig {
            min_area_yaw: true,
            ..Default::default()
        },
    );
    let (m_pca, m_area) = (median(pca.clone()), median(min_area.clone()));
    eprintln!("clean: median 3D IoU with the truth: PCA yaw {m_pca:.3}, min-area yaw {m_area:.3} over {} boxes", pca.len());
    assert!(m_pca > 0.85, "{m_pca}");
    assert!(m_area > 0.85, "{m_area}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn realistic_world_runs_and_records_failures() {
    let dir = std::env::temp_dir().join(format!("la3d-pipeline-realistic-{}", std::process::id()));
    synth(&dir, 12, 22, Profile::Realistic);
    let (ious, report) = own_ious(&dir, &PipelineConfig::default());
    assert_eq!(report.boxes + report.unlabelled.len(), report.objects);
    assert!(
        report.boxes as f64 >= 0.9 * report.selected as f64,
        "{report:?}"
    );
    assert!(ious.iter().all(|v| (0.0..=1.0).contains(v)));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Spearman's rank correlation (average ranks for ties).
fn spearman(a: &[f64], b: &[f64]) -> f64 {
    fn ranks(v: &[f64]) -> Vec<f64> {
        let mut idx: Vec<usize> = (0..v.len()).collect();
        idx.sort_by(|&i, &j| v[i].total_cmp(&v[j]));
        let mut r = vec![0.0; v.len()];
        let mut i = 0;
        while i < idx.len() {
            let mut j = i;
            while j + 1 < idx.len() && v[idx[j + 1]] == v[idx[i]] {
                j += 1;
            }
            for k in i..=j {
                r[idx[k]] = (i + j) as f64 / 2.0;
            }
            i = j + 1;
        }
        r
    }
    let (ra, rb) = (ranks(a), ranks(b));
    let n = ra.len() as f64;
    let (ma, mb) = (ra.iter().sum::<f64>() / n, rb.iter().sum::<f64>() / n);
    let cov: f64 = ra.iter().zip(&rb).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = ra.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = rb.iter().map(|y| (y - mb).powi(2)).sum();
    cov / (va * vb).sqrt()
}

/// The world in `dir` labelled: its box count and the Spearman correlations of the own
/// and the dataset score with the true 3D IoU (printed with the seed).
fn score_spearmans(dir: &Path, seed: u64) -> (usize, f64, f64) {
    let (triples, _) = ious_and_both_scores(dir, &PipelineConfig::default());
    let ious: Vec<f64> = triples.iter().map(|t| t.0).collect();
    let own: Vec<f64> = triples.iter().map(|t| t.1).collect();
    let dataset: Vec<f64> = triples.iter().map(|t| t.2).collect();
    let (rho_own, rho_dataset) = (spearman(&own, &ious), spearman(&dataset, &ious));
    eprintln!(
        "seed {seed}: Spearman with the true 3D IoU over {} boxes: own score {rho_own:.3}, \
         dataset score {rho_dataset:.3}",
        ious.len()
    );
    (ious.len(), rho_own, rho_dataset)
}

#[test]
fn the_score_ranks_boxes_by_true_iou_on_the_realistic_world() {
    let seed = 9;
    let dir = std::env::temp_dir().join(format!("la3d-pipeline-score-{}", std::process::id()));
    synth(&dir, 200, seed, Profile::Realistic);
    let (boxes, rho_own, rho_dataset) = score_spearmans(&dir, seed);
    assert!(boxes > 300);
    assert!(rho_own >= 0.5, "{rho_own}");
    assert!(rho_dataset >= 0.45, "{rho_dataset}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Beyond the hard profile, where a global metric-scale error makes most boxes bad, the
/// image's scale read from its boxes' sizes against their categories' must rank boxes
/// clearly better than each box's own evidence can.
#[test]
fn the_dataset_score_sees_the_images_scale_on_a_world_beyond_hard() {
    let seed = 11;
    let errors = la3d_synth::models::ErrorModel {
        relative_warp: 0.12,
        relative_noise: 0.04,
        metric_noise: 0.15,
        metric_scale_error: 0.45,
        focal_error: 0.18,
        outlier_fraction: 0.6,
        match_noise_px: 4.5,
        axis_stretch: 0.28,
        vertex_noise: 0.03,
        elevation_noise_deg: 15.0,
        ..la3d_synth::models::ErrorModel::of(Profile::Hard)
    };
    let dir = std::env::temp_dir().join(format!("la3d-pipeline-beyond-{}", std::process::id()));
    la3d_testkit::synth_with_errors(&dir, 150, seed, Profile::Hard, Some(errors));
    let (boxes, rho_own, rho_dataset) = score_spearmans(&dir, seed);
    assert!(boxes > 250);
    assert!(rho_dataset >= rho_own + 0.1, "{rho_dataset} vs {rho_own}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn relative_depth_is_aligned_to_metric_depth() {
    let camera = PinholeCamera::new(100.0, 100.0, 49.5, 49.5, 100, 100).unwrap();
    let truth: Vec<f32> = (0..10_000).map(|i| 2.0 + (i % 97) as f32 * 0.1).collect();
    let relative = DepthMap::new(100, 100, truth.iter().map(|z| z * 0.3).collect()).unwrap();
    let mut metric_values: Vec<f32> = truth.iter().map(|z| z * 1.1).collect();
    for v in metric_values.iter_mut().step_by(3) {
        *v *= 3.0; // a third of the pixels grossly wrong
    }
    let metric = DepthMap::new(100, 100, metric_values).unwrap();
    let s = scene_stage(
        camera,
        None,
        Some(&relative),
        Some(&metric),
        RelativeKind::Depth,
        &PipelineConfig::default(),
    )
    .unwrap();
    assert!(
        (s.alignment_scale / (1.1 / 0.3) - 1.0).abs() < 1e-3,
        "{}",
        s.alignment_scale
    );
    assert!((f64::from(s.depth.values_m[5]) / (f64::from(truth[5]) * 1.1) - 1.0).abs() < 1e-3);
    assert!(scene_stage(
        camera,
        None,
        Some(&relative),
        None,
        RelativeKind::Depth,
        &PipelineConfig::default()
    )
    .is_err());
}

/// Maps right up to a scale and a shift: affine disparity (Depth Anything) and affine
/// depth, with a third of the metric pixels grossly wrong, align to the metric depth they
/// were made from; a scale-only fit cannot (the test shows it is off).
#[test]
fn affine_relative_maps_are_aligned_by_scale_and_shift() {
    let camera = PinholeCamera::new(100.0, 100.0, 49.5, 49.5, 100, 100).unwrap();
    let truth: Vec<f32> = (0..10_000).map(|i| 2.0 + (i % 97) as f32 * 0.1).collect();
    let mut metric_values = truth.clone();
    for v in metric_values.iter_mut().step_by(3) {
        *v *= 3.0;
    }
    let metric = DepthMap::new(100, 100, metric_values).unwrap();
    // disparity = 0.7 / z + 0.2 ; affine depth = 0.4 z - 0.5 (negative near the camera).
    let disparity: Vec<f32> = truth.iter().map(|z| 0.7 / z + 0.2).collect();
    let affine_depth: Vec<f32> = truth.iter().map(|z| 0.4 * z - 0.5).collect();
    let map = |values: Vec<f32>| DepthMap {
        width: 100,
        height: 100,
        values_m: values,
    };
    for (kind, values, scale, shift) in [
        (
            RelativeKind::AffineDisparity,
            disparity,
            1.0 / 0.7,
            -0.2 / 0.7,
        ),
        (
            RelativeKind::AffineDepth,
            affine_depth,
            1.0 / 0.4,
            0.5 / 0.4,
        ),
    ] {
        let rel = map(values);
        let s = scene_stage(
            camera,
            None,
            Some(&rel),
            Some(&metric),
            kind,
            &PipelineConfig::default(),
        )
        .unwrap();
        assert!(
            (s.alignment_scale - scale).abs() < 1e-3 * scale.abs()
                && (s.alignment_shift - shift).abs() < 1e-3 * shift.abs(),
            "{kind:?}: {} {}",
            s.alignment_scale,
            s.alignment_shift
        );
        for i in [0usize, 5, 96, 9_999] {
            let want = f64::from(truth[i]);
            assert!(
                (f64::from(s.depth.values_m[i]) - want).abs() < 1e-3 * want,
                "{kind:?} pixel {i}: {} against {want}",
                s.depth.values_m[i]
            );
        }
        if kind == RelativeKind::AffineDepth {
            let scale_only = scene_stage(
                camera,
                None,
                Some(&rel),
                Some(&metric),
                RelativeKind::Depth,
                &PipelineConfig::default(),
            )
            .unwrap();
            let (got, want) = (scale_only.depth.values_m[0], truth[0]);
            assert!((got - want).abs() > 0.05 * want, "{got} {want}");
        }
    }
}

#[test]
fn a_scene_rebuilt_from_its_summary_is_the_scene_the_stage_computed() {
    let dir = std::env::temp_dir().join(format!("la3d-pipeline-summary-{}", std::process::id()));
    // The clean world writes an aligned depth map beside relative and metric depth.
    synth(&dir, 2, 5, Profile::Clean);
    let coco = parse_instances(
        "instances.json",
        &std::fs::read(dir.join("instances.json")).unwrap(),
    )
    .unwrap();
    let root = dir.join("artifacts");
    let sources = la3d_pipeline::jobs::Sources::artifacts(&root);
    let config = PipelineConfig::default();
    for image in &coco.images {
        for drop_aligned in [false, true] {
            let stem_dir = root.join(image_stem(image));
            if drop_aligned {
                std::fs::remove_file(stem_dir.join("depth_map.npy")).unwrap();
            }
            assert!(stem_dir.join("relative_depth.npy").is_file());
            let (scene, summary) = run_scene(&sources, image, &config).unwrap();
            let expected = if drop_aligned {
                DepthSource::RelativeDepth
            } else {
                DepthSource::DepthMap
            };
            assert_eq!(summary.depth_source, expected);
            let json = serde_json::to_string(&summary).unwrap();
            let back = load_scene(&sources, image, &serde_json::from_str(&json).unwrap()).unwrap();
            let bits = |d: &DepthMap| d.values_m.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert!(bits(&back.depth) == bits(&scene.depth), "depth differs");
            assert_eq!(back.camera, scene.camera);
            assert_eq!(back.ground, scene.ground);
        }
    }
    let gone = coco.images[0].clone();
    std::fs::remove_file(root.join(image_stem(&gone)).join("relative_depth.npy")).unwrap();
    let summary = run_scene(&sources, &coco.images[1], &config).unwrap().1;
    let err = load_scene(&sources, &gone, &summary).unwrap_err();
    assert!(err.message.contains("relative_depth.npy"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_baseline_labels_the_world_and_labelany3d_beats_it() {
    let dir = std::env::temp_dir().join(format!("la3d-pipeline-baseline-{}", std::process::id()));
    // The clean world: exact depth, so the gap is the methods' own.
    synth(&dir, 40, 31, Profile::Clean);
    let (ours, _) = own_ious(&dir, &PipelineConfig::default());
    let (baseline, report) = own_ious(
        &dir,
        &PipelineConfig {
            method: la3d_pipeline::Method::Baseline,
            ..Default::default()
        },
    );
    assert_eq!(report.boxes + report.unlabelled.len(), report.objects);
    assert!(report.unlabelled.iter().all(|u| !u.code.is_empty()));
    let (m_ours, m_base) = (median(ours), median(baseline));
    eprintln!("clean: median 3D IoU LabelAny3D {m_ours:.3}, baseline {m_base:.3}");
    assert!(m_base > 0.3, "the baseline finds the objects: {m_base}");
    assert!(m_ours > m_base + 0.2, "{m_ours} vs {m_base}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn without_matches_the_heading_search_finds_the_pose_and_beats_the_baseline() {
    let dir = std::env::temp_dir().join(format!("la3d-pipeline-model-free-{}", std::process::id()));
    synth(&dir, 30, 37, Profile::Clean);
    // Take the matches away: the pipeline must fall back to the search on its own.
    for entry in std::fs::read_dir(dir.join("artifacts")).unwrap() {
        let objects = entry.unwrap().path().join("objects");
        for f in std::fs::read_dir(&objects).into_iter().flatten() {
            let p = f.unwrap().path();
            if p.to_string_lossy().ends_with(".matches.npy") {
                std::fs::remove_file(p).unwrap();
            }
        }
    }
    let (searched, report) = own_ious(&dir, &PipelineConfig::default());
    assert_eq!(report.boxes + report.unlabelled.len(), report.objects);
    assert!(report.boxes >= 25, "{report:?}");
    let (baseline, _) = own_ious(
        &dir,
        &PipelineConfig {
            method: la3d_pipeline::Method::Baseline,
            ..Default::default()
        },
    );
    let (m_search, m_base) = (median(searched), median(baseline));
    eprintln!(
        "clean, no matches: median 3D IoU heading search {m_search:.3}, baseline {m_base:.3}"
    );
    assert!(m_search > 0.75, "{m_search}");
    assert!(m_search > m_base + 0.2, "{m_search} vs {m_base}");
    let coco = parse_instances(
        "instances.json",
        &std::fs::read(dir.join("instances.json")).unwrap(),
    )
    .unwrap();
    let (labels, _) = label_dataset(
        &coco,
        &la3d_pipeline::jobs::Sources::artifacts(&dir.join("artifacts")),
        &SelectionRules::default(),
        &PipelineConfig::default(),
    );
    assert!(labels
        .annotations
        .iter()
        .all(|a| a.diagnostics.as_ref().unwrap()["pose"] == "model_free"));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Metric and relative AP3D (Omni3D's protocol, la3d-eval) of `labels` on the world in
/// `dir`.
fn ap3d(dir: &Path, labels: &la3d_formats::coco3d::Coco3dFile) -> (f64, f64) {
    use la3d_eval::omni3d::{evaluate_3d, Options};
    let gt = parse_coco3d("gt", &std::fs::read(dir.join("coco3d_gt.json")).unwrap()).unwrap();
    let predictions = la3d_formats::coco3d::Predictions::Coco3d(labels.clone());
    let metric = evaluate_3d(&gt, &predictions, &Options::default()).0;
    let relative = Options {
        relative: true,
        ..Options::default()
    };
    let relative = evaluate_3d(&gt, &predictions, &relative).0;
    (metric.summary.AP, relative.summary.AP)
}

/// What calibrating the scale should do to a world's metric AP3D.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Expect {
    Gain,
    /// No spread of scale between the images: no image is rescaled.
    Same,
    /// Images without scale errors, and few: the estimate is noise, and costs (why
    /// calibration is off by default).
    Loss,
}

/// Rescaling each image's boxes by the scale the dataset's boxes estimate for it raises
/// the metric AP3D on every world with a scale error (realistic, hard and one beyond hard,
/// whose error levels no profile has), leaves the clean world's boxes as they were, costs
/// on a small clean world, and moves the relative AP3D only by its scale scan's grid
/// (steps of 0.1), which a precise box notices.
#[test]
fn calibrating_the_scale_gains_where_images_scales_are_off() {
    let beyond = la3d_synth::models::ErrorModel {
        metric_scale_error: 0.45,
        focal_error: 0.18,
        outlier_fraction: 0.5,
        ..la3d_synth::models::ErrorModel::of(Profile::Hard)
    };
    let worlds = [
        ("clean", Profile::Clean, None, 200, 13, Expect::Same),
        ("small clean", Profile::Clean, None, 60, 1, Expect::Loss),
        ("realistic", Profile::Realistic, None, 200, 13, Expect::Gain),
        ("hard", Profile::Hard, None, 200, 13, Expect::Gain),
        (
            "beyond hard",
            Profile::Hard,
            Some(beyond),
            200,
            13,
            Expect::Gain,
        ),
    ];
    for (name, profile, errors, images, seed, expect) in worlds {
        let dir = std::env::temp_dir().join(format!(
            "la3d-pipeline-calibrate-{}-{}",
            name.replace([' ', ','], "-"),
            std::process::id()
        ));
        la3d_testkit::synth_with_errors(&dir, images, seed, profile, errors);
        let coco = parse_instances(
            "instances.json",
            &std::fs::read(dir.join("instances.json")).unwrap(),
        )
        .unwrap();
        let (raw, _) = label_dataset(
            &coco,
            &la3d_pipeline::jobs::Sources::artifacts(&dir.join("artifacts")),
            &SelectionRules::default(),
            &PipelineConfig::default(),
        );
        let mut calibrated = raw.clone();
        la3d_pipeline::dataset_score::rescore(
            &mut calibrated.annotations,
            &PipelineConfig {
                calibrate_scale: true,
                ..PipelineConfig::default()
            },
        );
        let ((metric_raw, relative_raw), (metric_cal, relative_cal)) =
            (ap3d(&dir, &raw), ap3d(&dir, &calibrated));
        eprintln!(
            "seed {seed}, {name} ({images} images): AP3D {metric_raw:.2} -> {metric_cal:.2} \
             calibrated, relative {relative_raw:.2} -> {relative_cal:.2}"
        );
        match expect {
            Expect::Same => assert_eq!(raw.annotations, calibrated.annotations, "{name}"),
            Expect::Gain => assert!(
                metric_cal > metric_raw,
                "{name}: {metric_raw} -> {metric_cal}"
            ),
            Expect::Loss => assert!(
                metric_cal < metric_raw,
                "{name}: {metric_raw} -> {metric_cal}"
            ),
        }
        // The relative metric scans scales in steps of 0.1: a rescaled box lands elsewhere
        // on the grid, which only a precise box (the small clean world's) notices.
        assert!(
            expect == Expect::Loss || (relative_cal - relative_raw).abs() < 2.0,
            "{name}: relative {relative_raw} -> {relative_cal}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
