//! `la3d quality`: the label-quality table on the synthetic world: the pipeline's boxes
//! scored against the world's truth with `la3d eval`'s metrics, per profile and variant.

use std::path::PathBuf;

use anyhow::{Context, Result};
use la3d_eval::omni3d::{evaluate_3d, Options, PerObject, Report};
use la3d_formats::coco::parse_instances;
use la3d_formats::coco3d::{parse_coco3d, Coco3dFile, Predictions};
use la3d_formats::selection::SelectionRules;
use la3d_pipeline::run::label_dataset;
use la3d_pipeline::{Method, PipelineConfig};
use la3d_synth::{generate, Profile, SynthOptions};

#[derive(clap::Args)]
pub struct Args {
    #[arg(long, default_value_t = 200)]
    images: usize,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Image sizes and intrinsics to draw from (as `la3d synth --cameras`); COCO3D val's
    /// embedded cameras when not given.
    #[arg(long)]
    cameras: Option<PathBuf>,
    /// Keep the generated datasets here (a temporary folder otherwise).
    #[arg(long)]
    work: Option<PathBuf>,
    /// Also print relative AP3D per class and variant, per profile.
    #[arg(long)]
    per_class: bool,
    /// Write every row with both reports in full (summary and per-category AP3D, AP25,
    /// AP50, AR3D, metric and relative) as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
}

pub fn run(args: &Args) -> Result<()> {
    let cameras = crate::synth::load_cameras(args.cameras.as_deref())?;
    let work = args.work.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("la3d-quality-{}", std::process::id()))
    });
    println!(
        "la3d quality: {} synthetic images per profile, seed {}; AP3D and AR3D x100 against the world's truth",
        args.images, args.seed
    );
    println!(
        "{:<10} {:<28} {:>6} {:>7} {:>7} {:>7} {:>7} {:>9} {:>9} {:>8}",
        "profile",
        "variant",
        "boxes",
        "AP3D",
        "AP25",
        "AP50",
        "AR3D",
        "rel AP3D",
        "rel AR3D",
        "rel s"
    );
    let mut rows = Vec::new();
    for profile in [Profile::Clean, Profile::Realistic, Profile::Hard] {
        let dir = work.join(profile.name());
        let options = SynthOptions {
            images: args.images,
            seed: args.seed,
            profile,
            cameras: cameras.clone(),
            errors: None,
        };
        let (coco, gt) = world(&options, &dir)?;
        let mut per_class: Vec<(&str, std::collections::BTreeMap<String, f64>)> = Vec::new();
        let mut table = Table {
            profile,
            gt: &gt,
            rows: &mut rows,
        };
        let reference = SelectionRules::default();
        // Omni3D's evaluation counts objects cut by the image border (up to a third
        // truncated) that the reference's selection skips; this variant labels them too.
        let keep_truncated = SelectionRules {
            max_border_pixels: u64::MAX,
            ..SelectionRules::default()
        };
        for (name, short, config, rules) in [
            (
                "matches + PnP, PCA yaw",
                "PCA",
                PipelineConfig::default(),
                &reference,
            ),
            (
                "(a) with truncated kept",
                "truncated",
                PipelineConfig::default(),
                &keep_truncated,
            ),
            (
                "matches + PnP, min-area yaw",
                "min-area",
                PipelineConfig {
                    min_area_yaw: true,
                    ..Default::default()
                },
                &reference,
            ),
            (
                "model-free pose search",
                "search",
                PipelineConfig {
                    model_free_pose: true,
                    ..Default::default()
                },
                &reference,
            ),
            (
                "baseline (OVM3D-Det)",
                "baseline",
                PipelineConfig {
                    method: Method::Baseline,
                    ..Default::default()
                },
                &reference,
            ),
            (
                "ensemble (visibility < 0.5)",
                "ensemble",
                PipelineConfig {
                    method: Method::Ensemble,
                    ..Default::default()
                },
                &reference,
            ),
            (
                "(c) with truncated kept",
                "base trunc",
                PipelineConfig {
                    method: Method::Baseline,
                    ..Default::default()
                },
                &keep_truncated,
            ),
        ] {
            let (labels, report) = label_dataset(
                &coco,
                &la3d_pipeline::jobs::Sources::artifacts(&dir.join("artifacts")),
                rules,
                &config,
            );
            let n = report.boxes;
            let scored = table.row(name, n, labels, AUTHORS_STEP);
            if short == "truncated" {
                // How much of (a)'s relative AP3D its score's ranking costs: the same boxes
                // ranked by their own relative 3D IoU, which no labeler knows.
                let oracle = ranked_by_own_iou(scored.labels.clone(), &scored.per_object);
                let name = "(a) trunc., ranked by IoU";
                table.row(name, n, oracle, AUTHORS_STEP);
            }
            // The relative metric with a scan fine enough to absorb each image's scale.
            let fine_name = match short {
                "truncated" => Some("(a) trunc., scale step 0.01"),
                "base trunc" => Some("(c) trunc., scale step 0.01"),
                _ => None,
            };
            if let Some(fine_name) = fine_name {
                table.row(fine_name, n, scored.labels, FINE_STEP);
            }
            per_class.push((short, scored.per_class));
        }
        // Perfect boxes whose only error is each image's metric-depth scale (the world's
        // truth, scaled). With tied scores AP3D is an arbitrary order's; ranked by their
        // own IoU it is the best any ranking reaches. Relative AR3D, which no ranking
        // changes, bounds relative AP3D from above.
        let bound = truth_at_metric_scale(&gt, &dir.join("synth_truth.json"))?;
        let n = bound.annotations.len();
        let tied = table.row("truth x s, scores tied", n, bound, AUTHORS_STEP);
        let ranked = ranked_by_own_iou(tied.labels.clone(), &tied.per_object);
        table.row("truth x s, ranked by IoU", n, ranked, AUTHORS_STEP);
        let same = tied.labels;
        table.row("truth x s, scale step 0.01", n, same, FINE_STEP);
        per_class.push(("truth x s", tied.per_class));
        if args.per_class {
            println!("  {} relative AP3D per class:", profile.name());
            let names: std::collections::BTreeSet<&String> =
                per_class.iter().flat_map(|(_, m)| m.keys()).collect();
            print!("  {:<14}", "class");
            for (variant, _) in &per_class {
                print!(" {variant:>10}");
            }
            println!();
            for n in names {
                print!("  {n:<14}");
                for (_, m) in &per_class {
                    match m.get(n) {
                        Some(v) if *v >= 0.0 => print!(" {v:>10.1}"),
                        _ => print!(" {:>10}", "-"),
                    }
                }
                println!();
            }
        }
    }
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_vec_pretty(&rows)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if args.work.is_none() {
        let _ = std::fs::remove_dir_all(&work);
    }
    Ok(())
}

/// One variant's labels with what scoring them found.
struct Scored {
    labels: Coco3dFile,
    /// Relative AP3D per class.
    per_class: std::collections::BTreeMap<String, f64>,
    /// Per ground-truth box, its best prediction under the relative metric.
    per_object: Vec<PerObject>,
}

/// The relative metric's scale scan as the authors' code steps it.
const AUTHORS_STEP: f64 = 0.1;
/// A scan fine enough to leave at most 0.5 % of an image's scale error.
const FINE_STEP: f64 = 0.01;

/// One row of the table as `--json` writes it: both reports in full, per category too.
#[derive(serde::Serialize)]
struct Row {
    profile: &'static str,
    variant: String,
    boxes: usize,
    relative_scale_step: f64,
    metric: Report,
    relative: Report,
}

/// One profile's part of the table: prints each row and keeps it for `--json`.
struct Table<'a> {
    profile: Profile,
    gt: &'a Coco3dFile,
    rows: &'a mut Vec<Row>,
}

impl Table<'_> {
    /// Scores one variant's labels (the relative metric's scan stepping by `scale_step`)
    /// and prints its row.
    fn row(&mut self, name: &str, boxes: usize, labels: Coco3dFile, scale_step: f64) -> Scored {
        let pred = Predictions::Coco3d(labels.clone());
        let (metric, _) = evaluate_3d(self.gt, &pred, &Options::default());
        let (relative, per_object) = evaluate_3d(
            self.gt,
            &pred,
            &Options {
                relative: true,
                relative_scale_step: scale_step,
                ..Default::default()
            },
        );
        let s = &metric.summary;
        println!(
            "{:<10} {:<28} {:>6} {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>9.2} {:>9.2} {:>8.3}",
            self.profile.name(),
            name,
            boxes,
            s.AP,
            s.AP25,
            s.AP50,
            s.AR3D,
            relative.summary.AP,
            relative.summary.AR3D,
            relative.relative.as_ref().map_or(1.0, |r| r.mean_scale)
        );
        let per_class = relative
            .categories
            .iter()
            .filter(|c| c.ground_truth > 0)
            .map(|c| (c.name.clone(), c.ap3d))
            .collect();
        self.rows.push(Row {
            profile: self.profile.name(),
            variant: name.to_string(),
            boxes,
            relative_scale_step: scale_step,
            metric,
            relative,
        });
        Scored {
            labels,
            per_class,
            per_object,
        }
    }
}

/// A synthetic world written into `dir`, read back: its COCO file and its COCO3D truth.
pub fn world(
    options: &SynthOptions,
    dir: &std::path::Path,
) -> Result<(la3d_formats::coco::Dataset, Coco3dFile)> {
    generate(options, &mut crate::synth::write_into(dir))?;
    let coco_path = dir.join("instances.json");
    let coco = parse_instances(
        &coco_path.display().to_string(),
        &std::fs::read(&coco_path)?,
    )?;
    let gt_path = dir.join("coco3d_gt.json");
    let gt = parse_coco3d(&gt_path.display().to_string(), &std::fs::read(&gt_path)?)?;
    Ok((coco, gt))
}

/// The labels with each box's score replaced by its own relative 3D IoU with the ground
/// truth it best matches (0 where it matches none): the ranking an oracle would give.
fn ranked_by_own_iou(mut labels: Coco3dFile, per_object: &[PerObject]) -> Coco3dFile {
    let iou_of: std::collections::HashMap<u64, f64> = per_object
        .iter()
        .filter_map(|o| Some((o.best_prediction_id?, o.iou3d)))
        .collect();
    for a in &mut labels.annotations {
        a.score = Some(iou_of.get(&a.id).copied().unwrap_or(0.0));
    }
    labels
}

/// The ground truth with every box scaled about the camera by its image's metric-depth
/// scale error (`synth_truth.json`'s `metric_depth_scale`), scored 1.
fn truth_at_metric_scale(gt: &Coco3dFile, truth_path: &std::path::Path) -> Result<Coco3dFile> {
    let text = std::fs::read(truth_path).with_context(|| truth_path.display().to_string())?;
    let truth: serde_json::Value = serde_json::from_slice(&text)?;
    let mut scale_of_coco_image = std::collections::HashMap::new();
    for (i, image) in truth["images"].as_array().into_iter().flatten().enumerate() {
        let (Some(id), Some(s)) = (
            image["image_id"].as_u64(),
            image["metric_depth_scale"].as_f64(),
        ) else {
            anyhow::bail!(
                "{}: images[{i}]: no image_id or metric_depth_scale",
                truth_path.display()
            );
        };
        scale_of_coco_image.insert(id, s);
    }
    let scale_of: std::collections::HashMap<u64, f64> = gt
        .images
        .iter()
        .filter_map(|im| Some((im.id, *scale_of_coco_image.get(&im.coco_image_id?)?)))
        .collect();
    let mut out = gt.clone();
    for a in &mut out.annotations {
        let s = scale_of.get(&a.image_id).copied().unwrap_or(1.0);
        for c in &mut a.bbox3D_cam {
            *c = c.map(|v| v * s);
        }
        a.center_cam = a.center_cam.map(|c| c.map(|v| v * s));
        a.dimensions = a.dimensions.map(|d| d.map(|v| v * s));
        a.score = Some(1.0);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_oracle_ranking_scores_each_box_by_its_own_iou_and_unmatched_boxes_zero() {
        let corners = [[0.0, 0.0, 5.0]; 8];
        let labels: Coco3dFile = serde_json::from_value(serde_json::json!({
            "images": [], "categories": [],
            "annotations": [
                {"id": 7, "image_id": 1, "category_id": 3, "bbox3D_cam": corners, "score": 0.1},
                {"id": 8, "image_id": 1, "category_id": 3, "bbox3D_cam": corners, "score": 0.9},
            ]
        }))
        .unwrap();
        let matched = |gt: u64, pred: Option<u64>, iou3d: f64| PerObject {
            image_id: 1,
            annotation_id: gt,
            category: "chair".into(),
            ignored: false,
            best_prediction_id: pred,
            iou3d,
            iou2d: None,
        };
        let ranked = ranked_by_own_iou(
            labels,
            &[matched(100, Some(7), 0.7), matched(101, None, 0.0)],
        );
        let scores: Vec<Option<f64>> = ranked.annotations.iter().map(|a| a.score).collect();
        assert_eq!(scores, [Some(0.7), Some(0.0)]);
    }
}
