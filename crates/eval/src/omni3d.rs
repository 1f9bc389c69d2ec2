//! Omni3D's 3D evaluation (AP3D / AR3D) and LabelAny3D's relative-layout variant, on
//! COCO3D ground truth and Omni3D-style predictions.

use std::collections::HashMap;

use la3d_formats::categories;
use la3d_formats::coco3d::{corners_of, xywh_to_xyxy, Coco3dFile, Predictions};
use la3d_geometry::iou::iou_omni3d;
use la3d_geometry::Point3;
use serde::Serialize;

use crate::engine::{evaluate, Accumulated, Dt, Gt, Params};

/// Which of a ground truth's 2D boxes the height rule measures and the relative metric
/// pairs predictions with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum GroundTruthBox2d {
    /// Omni3D's configured protocol (`Base.yaml`'s `TRUNC_2D_BOXES: True`): the height is
    /// `bbox2D_trunc`'s (the projected box cut to the image), else `bbox2D_proj`'s, else
    /// `bbox2D_tight`'s; the relative metric pairs by `bbox2D_trunc` (else tight, else
    /// projected), as the authors' `compute_optimal_scale` does.
    #[default]
    Truncated,
    /// la3d's earlier rule: the height of `bbox2D_proj` (else tight), pairs by
    /// `bbox2D_tight` (else projected).
    Projected,
}

/// Omni3D's ground-truth filter settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct IgnoreRules {
    pub visibility_threshold: f64,
    pub truncation_threshold: f64,
    pub min_height_fraction: f64,
    pub max_height_fraction: f64,
    pub max_depth_m: f64,
    pub max_depth_error: f64,
    pub box_2d: GroundTruthBox2d,
}

impl Default for IgnoreRules {
    fn default() -> Self {
        Self {
            visibility_threshold: 1.0 / 3.0,
            truncation_threshold: 1.0 / 3.0,
            min_height_fraction: 0.0625,
            max_height_fraction: 1.5,
            max_depth_m: 1e8,
            max_depth_error: 0.5,
            box_2d: GroundTruthBox2d::Truncated,
        }
    }
}

const IGNORED_NAMES: [&str; 3] = ["dontcare", "ignore", "void"];

/// A ground-truth box with what evaluation needs.
#[derive(Debug, Clone, PartialEq)]
pub struct GtBox {
    pub id: u64,
    pub image_id: u64,
    pub category_id: u64,
    pub category_name: String,
    pub corners: [Point3<f64>; 8],
    pub depth_m: f64,
    pub bbox2d_xyxy: Option<[f64; 4]>,
    pub ignore: bool,
}

/// A predicted box.
#[derive(Debug, Clone, PartialEq)]
pub struct PredBox {
    /// Position in the prediction file (or the annotation id of a COCO3D file).
    pub id: u64,
    pub image_id: u64,
    pub category_id: u64,
    pub score: f64,
    pub corners: [Point3<f64>; 8],
    /// The prediction's `depth` (mean corner z when absent); the depth-range split uses
    /// it even after relative-mode scaling.
    pub depth_m: f64,
    pub bbox2d_xyxy: Option<[f64; 4]>,
}

fn known(b: [f64; 4]) -> Option<[f64; 4]> {
    (!b.iter().all(|v| *v == -1.0)).then_some(b)
}

fn mean_z(c: &[Point3<f64>; 8]) -> f64 {
    c.iter().map(|p| p.z).sum::<f64>() / 8.0
}

/// Ground truth of a COCO3D file with Omni3D's ignore flags.
pub fn ground_truth(file: &Coco3dFile, rules: &IgnoreRules) -> Vec<GtBox> {
    let heights: HashMap<u64, f64> = file
        .images
        .iter()
        .map(|i| (i.id, f64::from(i.height)))
        .collect();
    let names: HashMap<u64, &str> = file
        .categories
        .iter()
        .map(|c| (c.id, c.name.as_str()))
        .collect();
    file.annotations
        .iter()
        .map(|a| {
            let corners = corners_of(&a.bbox3D_cam);
            let center_z = a.center_cam.map_or_else(|| mean_z(&corners), |c| c[2]);
            let image_h = heights.get(&a.image_id).copied().unwrap_or(f64::NAN);
            let name = if a.category_name.is_empty() {
                names.get(&a.category_id).copied().unwrap_or("").to_string()
            } else {
                a.category_name.clone()
            };
            let dims = a.dimensions.unwrap_or([1.0; 3]);
            let (trunc, proj, tight) = (
                known(a.bbox2D_trunc),
                known(a.bbox2D_proj),
                known(a.bbox2D_tight),
            );
            let (height_box, pair_box) = match rules.box_2d {
                GroundTruthBox2d::Truncated => (trunc.or(proj).or(tight), trunc.or(tight).or(proj)),
                GroundTruthBox2d::Projected => (proj.or(tight), tight.or(proj)),
            };
            let height_2d = height_box.map(|b| b[3] - b[1]);
            let mut ignore = a.behind_camera || !a.valid3D;
            if !ignore {
                ignore |= dims.iter().any(|d| *d <= 0.0);
                ignore |= center_z > rules.max_depth_m;
                ignore |= a.lidar_pts == 0 || a.segmentation_pts == 0;
                ignore |= a.depth_error > rules.max_depth_error;
                if let Some(h) = height_2d {
                    ignore |= h <= rules.min_height_fraction * image_h;
                    ignore |= h >= rules.max_height_fraction * image_h;
                }
                ignore |= a.truncation >= 0.0 && a.truncation >= rules.truncation_threshold;
                ignore |= a.visibility >= 0.0 && a.visibility <= rules.visibility_threshold;
                ignore |= IGNORED_NAMES.contains(&name.as_str());
            }
            GtBox {
                id: a.id,
                image_id: a.image_id,
                category_id: a.category_id,
                category_name: name,
                corners,
                depth_m: center_z,
                bbox2d_xyxy: pair_box,
                ignore,
            }
        })
        .collect()
}

/// Predictions of either accepted form.
pub fn predictions(p: &Predictions) -> Vec<PredBox> {
    match p {
        Predictions::List(list) => list
            .iter()
            .enumerate()
            .map(|(i, d)| {
                let corners = corners_of(&d.bbox3D);
                PredBox {
                    id: i as u64 + 1,
                    image_id: d.image_id,
                    category_id: d.category_id,
                    score: d.score,
                    depth_m: d.depth.unwrap_or_else(|| mean_z(&corners)),
                    corners,
                    bbox2d_xyxy: d.bbox.map(xywh_to_xyxy),
                }
            })
            .collect(),
        Predictions::Coco3d(f) => f
            .annotations
            .iter()
            .map(|a| {
                let corners = corners_of(&a.bbox3D_cam);
                PredBox {
                    id: a.id,
                    image_id: a.image_id,
                    category_id: a.category_id,
                    score: a.score.unwrap_or(1.0),
                    depth_m: mean_z(&corners),
                    corners,
                    bbox2d_xyxy: known(a.bbox2D_tight).or(known(a.bbox2D_proj)),
                }
            })
            .collect(),
    }
}

/// Which categories are evaluated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CategorySet {
    /// Every category of the ground-truth file.
    All,
    /// The 70 categories of COCO3D's evaluation.
    Coco3d,
}

pub fn iou_2d(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = w * h;
    let union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter;
    if union > 0.0 {
        inter / union
    } else {
        0.0
    }
}

/// The 13 Omni3D summary numbers (x100) plus AR3D.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[allow(non_snake_case)]
pub struct Summary {
    pub AP: f64,
    pub AP15: f64,
    pub AP25: f64,
    pub AP50: f64,
    pub AP_near: f64,
    pub AP_medium: f64,
    pub AP_far: f64,
    pub AR1: f64,
    pub AR10: f64,
    pub AR100: f64,
    pub AR_near: f64,
    pub AR_medium: f64,
    pub AR_far: f64,
    /// OVMono3D's AR3D: per category the mean over thresholds of the recall at maxDets
    /// 100, then the mean over categories.
    pub AR3D: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CategoryRow {
    pub category_id: u64,
    pub name: String,
    pub ground_truth: usize,
    pub predictions: usize,
    pub ap3d: f64,
    /// AP at the single IoU thresholds 0.25 and 0.5 (x100, -1 without ground truth).
    pub ap25: f64,
    pub ap50: f64,
    pub ar3d: f64,
    /// Mean over the category's ground truth of the 3D IoU with its best same-category
    /// prediction in the image (0 when there is none).
    pub mean_best_iou3d: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PerObject {
    pub image_id: u64,
    pub annotation_id: u64,
    pub category: String,
    pub ignored: bool,
    pub best_prediction_id: Option<u64>,
    pub iou3d: f64,
    pub iou2d: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Relative {
    /// Mean of the per-image scales over images with at least one pair.
    pub mean_scale: f64,
    pub images_with_pairs: usize,
    pub pairs: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    pub summary: Summary,
    pub categories: Vec<CategoryRow>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub relative: Option<Relative>,
    pub ground_truth: usize,
    pub ground_truth_ignored: usize,
    pub predictions: usize,
}

fn to_pct(v: f64) -> f64 {
    if v < 0.0 {
        v
    } else {
        100.0 * v
    }
}

fn summarize(acc: &Accumulated) -> Summary {
    let s = |ap: bool, iou: Option<f64>, range: &str, md: usize| {
        to_pct(acc.summarize(ap, iou, range, md, None))
    };
    Summary {
        AP: s(true, None, "all", 100),
        AP15: s(true, Some(0.15), "all", 100),
        AP25: s(true, Some(0.25), "all", 100),
        AP50: s(true, Some(0.5), "all", 100),
        AP_near: s(true, None, "near", 100),
        AP_medium: s(true, None, "medium", 100),
        AP_far: s(true, None, "far", 100),
        AR1: s(false, None, "all", 1),
        AR10: s(false, None, "all", 10),
        AR100: s(false, None, "all", 100),
        AR_near: s(false, None, "near", 100),
        AR_medium: s(false, None, "medium", 100),
        AR_far: s(false, None, "far", 100),
        AR3D: s(false, None, "all", 100),
    }
}

/// Per image, the scale of the scan `step, 2 step, ..., 3.5` (from 1, strict
/// improvements) maximising the mean 3D IoU of predictions paired by 2D IoU > 0.75 with
/// the ground truth (any category).
fn relative_scales(gt: &[GtBox], pred: &[PredBox], step: f64) -> (HashMap<u64, f64>, Relative) {
    let mut gt_by_image: HashMap<u64, Vec<usize>> = HashMap::new();
    for (i, g) in gt.iter().enumerate() {
        gt_by_image.entry(g.image_id).or_default().push(i);
    }
    let mut pred_by_image: HashMap<u64, Vec<usize>> = HashMap::new();
    for (i, p) in pred.iter().enumerate() {
        pred_by_image.entry(p.image_id).or_default().push(i);
    }
    // k / (1 / step) rather than k * step: the default scan then hits 0.1, 0.2, ...
    // exactly, as the authors' code does (3 * 0.1 is not 0.3).
    let per_unit = 1.0 / step;
    let steps = if per_unit.is_finite() && per_unit > 0.0 {
        (RELATIVE_SCALE_MAX * per_unit + 1e-9).floor() as u32
    } else {
        0
    };
    let scan: Vec<f64> = (1..=steps).map(|k| f64::from(k) / per_unit).collect();
    let mut scales = HashMap::new();
    let (mut sum, mut images, mut n_pairs) = (0.0, 0usize, 0usize);
    let mut image_ids: Vec<u64> = pred_by_image.keys().copied().collect();
    image_ids.sort_unstable();
    for img in image_ids {
        let preds = &pred_by_image[&img];
        let gts = gt_by_image.get(&img).map_or(&[][..], Vec::as_slice);
        let mut pairs = Vec::new();
        for &p in preds {
            let Some(pb) = pred[p].bbox2d_xyxy else {
                continue;
            };
            let best = gts
                .iter()
                .filter_map(|&g| gt[g].bbox2d_xyxy.map(|gb| (g, iou_2d(&pb, &gb))))
                .fold(None, |acc: Option<(usize, f64)>, (g, v)| match acc {
                    Some((_, bv)) if bv >= v => acc,
                    _ => Some((g, v)),
                });
            if let Some((g, v)) = best {
                if v > 0.75 {
                    pairs.push((p, g));
                }
            }
        }
        if pairs.is_empty() {
            scales.insert(img, 1.0);
            continue;
        }
        let mean_iou = |s: f64| {
            pairs
                .iter()
                .map(|&(p, g)| {
                    iou_omni3d(
                        &pred[p].corners.map(|c| Point3::from(c.coords * s)),
                        &gt[g].corners,
                    )
                })
                .sum::<f64>()
                / pairs.len() as f64
        };
        let (mut best_s, mut best) = (1.0, mean_iou(1.0));
        for &s in &scan {
            let v = mean_iou(s);
            if v > best {
                best = v;
                best_s = s;
            }
        }
        scales.insert(img, best_s);
        sum += best_s;
        images += 1;
        n_pairs += pairs.len();
    }
    let mean_scale = if images > 0 { sum / images as f64 } else { 1.0 };
    (
        scales,
        Relative {
            mean_scale,
            images_with_pairs: images,
            pairs: n_pairs,
        },
    )
}

/// Evaluation options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Options {
    pub categories: CategorySet,
    pub relative: bool,
    /// Step of the relative metric's scale scan, which covers `step, 2 step, ...` up to
    /// [`RELATIVE_SCALE_MAX`]. The authors' code steps by 0.1 (the default); the paper
    /// says only "a grid search within a bounded interval". A step that is not positive
    /// scans nothing (every scale stays 1); the caller bounds it from below, as the scan
    /// costs `3.5 / step` IoUs per pair.
    pub relative_scale_step: f64,
    pub rules: IgnoreRules,
}

/// The largest scale the relative metric's scan tries (the authors' code).
pub const RELATIVE_SCALE_MAX: f64 = 3.5;

impl Default for Options {
    fn default() -> Self {
        Self {
            categories: CategorySet::All,
            relative: false,
            relative_scale_step: 0.1,
            rules: IgnoreRules::default(),
        }
    }
}

/// Evaluates predictions against COCO3D ground truth; also returns one line per ground
/// truth box for `--per-object`.
pub fn evaluate_3d(
    gt_file: &Coco3dFile,
    pred: &Predictions,
    options: &Options,
) -> (Report, Vec<PerObject>) {
    let gt = ground_truth(gt_file, &options.rules);
    let mut pred = predictions(pred);
    let mut category_ids: Vec<u64> = gt_file
        .categories
        .iter()
        .filter(|c| match options.categories {
            CategorySet::All => true,
            CategorySet::Coco3d => categories::by_omni3d_id(c.id as u32)
                .is_some_and(|known| known.name == c.name && categories::in_coco3d_eval(&c.name)),
        })
        .map(|c| c.id)
        .collect();
    category_ids.sort_unstable();
    let mut image_ids: Vec<u64> = gt_file.images.iter().map(|i| i.id).collect();
    image_ids.sort_unstable();

    let relative = if options.relative {
        let (scales, summary) = relative_scales(&gt, &pred, options.relative_scale_step);
        for p in &mut pred {
            let s = scales.get(&p.image_id).copied().unwrap_or(1.0);
            p.corners = p.corners.map(|c| Point3::from(c.coords * s));
        }
        Some(summary)
    } else {
        None
    };

    let gts: Vec<Gt> = gt
        .iter()
        .map(|g| Gt {
            id: g.id,
            image_id: g.image_id,
            category_id: g.category_id,
            ignore: g.ignore,
            crowd: false,
            range_value: g.depth_m,
        })
        .collect();
    let dts: Vec<Dt> = pred
        .iter()
        .map(|p| Dt {
            id: p.id,
            image_id: p.image_id,
            category_id: p.category_id,
            score: p.score,
            range_value: p.depth_m,
        })
        .collect();
    let acc = evaluate(
        &Params::omni3d(),
        &image_ids,
        &category_ids,
        &gts,
        &dts,
        |d, g| iou_omni3d(&pred[d].corners, &gt[g].corners),
    );

    let per_object = per_object(&gt, &pred);
    let names: HashMap<u64, &str> = gt_file
        .categories
        .iter()
        .map(|c| (c.id, c.name.as_str()))
        .collect();
    let categories: Vec<CategoryRow> = category_ids
        .iter()
        .enumerate()
        .map(|(k, &id)| {
            let objects: Vec<&PerObject> = gt
                .iter()
                .zip(&per_object)
                .filter(|(g, _)| g.category_id == id)
                .map(|(_, o)| o)
                .collect();
            CategoryRow {
                category_id: id,
                name: names.get(&id).copied().unwrap_or("").to_string(),
                ground_truth: objects.len(),
                predictions: pred.iter().filter(|p| p.category_id == id).count(),
                ap3d: to_pct(acc.summarize(true, None, "all", 100, Some(&[k]))),
                ap25: to_pct(acc.summarize(true, Some(0.25), "all", 100, Some(&[k]))),
                ap50: to_pct(acc.summarize(true, Some(0.5), "all", 100, Some(&[k]))),
                ar3d: to_pct(acc.summarize(false, None, "all", 100, Some(&[k]))),
                mean_best_iou3d: if objects.is_empty() {
                    0.0
                } else {
                    objects.iter().map(|o| o.iou3d).sum::<f64>() / objects.len() as f64
                },
            }
        })
        .collect();
    let report = Report {
        summary: summarize(&acc),
        categories,
        relative,
        ground_truth: gt.len(),
        ground_truth_ignored: gt.iter().filter(|g| g.ignore).count(),
        predictions: pred.len(),
    };
    (report, per_object)
}

fn per_object(gt: &[GtBox], pred: &[PredBox]) -> Vec<PerObject> {
    let mut by_cell: HashMap<(u64, u64), Vec<usize>> = HashMap::new();
    for (i, p) in pred.iter().enumerate() {
        by_cell
            .entry((p.image_id, p.category_id))
            .or_default()
            .push(i);
    }
    gt.iter()
        .map(|g| {
            let best = by_cell
                .get(&(g.image_id, g.category_id))
                .into_iter()
                .flatten()
                .map(|&p| (p, iou_omni3d(&pred[p].corners, &g.corners)))
                .fold(None, |acc: Option<(usize, f64)>, (p, v)| match acc {
                    Some((_, bv)) if bv >= v => acc,
                    _ => Some((p, v)),
                });
            PerObject {
                image_id: g.image_id,
                annotation_id: g.id,
                category: g.category_name.clone(),
                ignored: g.ignore,
                best_prediction_id: best.map(|(p, _)| pred[p].id),
                iou3d: best.map_or(0.0, |(_, v)| v),
                iou2d: best.and_then(|(p, _)| match (pred[p].bbox2d_xyxy, g.bbox2d_xyxy) {
                    (Some(a), Some(b)) => Some(iou_2d(&a, &b)),
                    _ => None,
                }),
            }
        })
        .collect()
}

/// The per-category table as text.
pub fn format_table(report: &Report) -> String {
    let width = report
        .categories
        .iter()
        .map(|c| c.name.len())
        .max()
        .unwrap_or(8)
        .max(8);
    let mut out = format!(
        "{:<width$}  {:>6}  {:>6}  {:>7}  {:>7}  {:>7}  {:>7}  {:>9}\n",
        "category", "gt", "pred", "AP3D", "AP25", "AP50", "AR3D", "mean IoU"
    );
    let cell = |v: f64| {
        if v < 0.0 {
            "-".to_string()
        } else {
            format!("{v:.2}")
        }
    };
    for c in &report.categories {
        out.push_str(&format!(
            "{:<width$}  {:>6}  {:>6}  {:>7}  {:>7}  {:>7}  {:>7}  {:>9.3}\n",
            c.name,
            c.ground_truth,
            c.predictions,
            cell(c.ap3d),
            cell(c.ap25),
            cell(c.ap50),
            cell(c.ar3d),
            c.mean_best_iou3d
        ));
    }
    let s = &report.summary;
    out.push_str(&format!(
        "\nAP3D {} | AP15 {} | AP25 {} | AP50 {} | near {} | medium {} | far {}\n",
        cell(s.AP),
        cell(s.AP15),
        cell(s.AP25),
        cell(s.AP50),
        cell(s.AP_near),
        cell(s.AP_medium),
        cell(s.AP_far)
    ));
    out.push_str(&format!(
        "AR1 {} | AR10 {} | AR100 {} | near {} | medium {} | far {} | AR3D {}\n",
        cell(s.AR1),
        cell(s.AR10),
        cell(s.AR100),
        cell(s.AR_near),
        cell(s.AR_medium),
        cell(s.AR_far),
        cell(s.AR3D)
    ));
    if let Some(r) = &report.relative {
        out.push_str(&format!(
            "relative layout: mean scale {:.3} over {} images ({} pairs)\n",
            r.mean_scale, r.images_with_pairs, r.pairs
        ));
    }
    out
}
