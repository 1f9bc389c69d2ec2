//! The dataset score: each box's own score, corrected by what the whole dataset knows
//! about its image.
//!
//! The error that dominates a box's true IoU is the metric depth's scale, one per image:
//! it leaves no trace in the box's own fit (the mesh still matches the mask and the aligned
//! depth). It does leave one in the sizes: when every object of an image is larger than
//! its category usually is in the dataset, the image's scale is likely too large. The
//! dataset score estimates each image's log-scale offset from its boxes' sizes against
//! their categories' medians, with shrinkage (a one-way random-effects model whose two
//! variances, between images and within one, come from the dataset itself), and
//! multiplies the box's own score by the IoU the box keeps if that offset is real. A
//! footprint near square leaves the reference's PCA yaw to the points' fine detail, so a
//! second factor is the expected IoU of the box with itself turned about up by a yaw error
//! that grows as the footprint squares up.
//!
//! Measured with `la3d score-study` (README): a product of the own score and the offset's
//! IoU held up across seeds and worlds better than an expectation over the offset's
//! posterior, which let a noisy offset estimate drown the own score's depth term.
//!
//! Pure computation over boxes; no I/O.

use std::collections::{BTreeMap, HashMap};

use la3d_formats::coco3d::Annotation;
use la3d_geometry::iou::box_overlap;
use la3d_geometry::ransac::median;
use la3d_geometry::{Box3D, Rotation3, Vector3};

use crate::PipelineConfig;

/// Yaw errors at which the footprint term is evaluated, as fractions of the largest one
/// (the midpoints of four equal parts of a uniform error).
const YAW_STEPS: [f64; 4] = [0.125, 0.375, 0.625, 0.875];

/// What the dataset score needs of one box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxFacts {
    pub image_id: u64,
    pub category_id: u64,
    pub box_in_cam: Box3D,
    pub mask_iou: f64,
    pub depth_residual: f64,
}

impl BoxFacts {
    /// The facts of a COCO3D record, when it has a valid camera box; a record without a
    /// mask IoU or a depth residual in its diagnostics counts as a perfect mask and depth.
    pub fn of(a: &Annotation) -> Option<Self> {
        let box_in_cam = Box3D::from_omni3d(a.center_cam?, a.dimensions?, a.R_cam?, 1e-6).ok()?;
        let diagnostic = |key: &str| {
            a.diagnostics
                .as_ref()
                .and_then(|d| d.get(key))
                .and_then(serde_json::Value::as_f64)
                .filter(|v| v.is_finite())
        };
        Some(Self {
            image_id: a.image_id,
            category_id: a.category_id,
            box_in_cam,
            mask_iou: diagnostic("mask_iou").unwrap_or(1.0),
            depth_residual: diagnostic("depth_residual").unwrap_or(0.0),
        })
    }

    /// What the scale prior keeps of the box: its log size (the cube root of its volume).
    pub fn size(&self) -> Option<SizeFact> {
        let v = self.box_in_cam.volume_m3();
        (v.is_finite() && v > 0.0).then(|| SizeFact {
            image_id: self.image_id,
            category_id: self.category_id,
            log_size: v.ln() / 3.0,
        })
    }
}

/// A box as the scale prior sees it (small, so a prior over millions of boxes fits).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SizeFact {
    pub image_id: u64,
    pub category_id: u64,
    pub log_size: f64,
}

/// An image's log-scale offset as the dataset sees it: posterior mean and variance.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ImageScale {
    pub log_offset: f64,
    pub variance: f64,
}

/// Each image's scale offset, estimated from all boxes of a dataset.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ScalePrior {
    images: HashMap<u64, ImageScale>,
    /// Spread of log sizes between images (scale errors) and within one (class spread,
    /// mesh errors), as standard deviations.
    pub between_sd: f64,
    pub within_sd: f64,
}

impl ScalePrior {
    pub fn from_boxes(boxes: &[BoxFacts]) -> Self {
        let sizes: Vec<SizeFact> = boxes.iter().filter_map(BoxFacts::size).collect();
        Self::from_sizes(&sizes)
    }

    pub fn from_sizes(sizes: &[SizeFact]) -> Self {
        let mut by_category: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
        for b in sizes {
            by_category
                .entry(b.category_id)
                .or_default()
                .push(b.log_size);
        }
        let medians: BTreeMap<u64, f64> = by_category
            .into_iter()
            .filter_map(|(c, mut v)| Some((c, median(&mut v)?)))
            .collect();
        let mut by_image: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
        for b in sizes {
            if let Some(m) = medians.get(&b.category_id) {
                by_image.entry(b.image_id).or_default().push(b.log_size - m);
            }
        }
        // One-way random effects, unbalanced: the method of moments (ANOVA) estimates.
        let k = by_image.len() as f64;
        let n: f64 = by_image.values().map(|v| v.len() as f64).sum();
        let mut out = Self::default();
        if k < 2.0 || n <= k {
            return out;
        }
        let mean_of = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let grand = by_image.values().flatten().sum::<f64>() / n;
        let between: f64 = by_image
            .values()
            .map(|v| v.len() as f64 * (mean_of(v) - grand).powi(2))
            .sum::<f64>()
            / (k - 1.0);
        let within: f64 = by_image
            .values()
            .map(|v| {
                let m = mean_of(v);
                v.iter().map(|e| (e - m).powi(2)).sum::<f64>()
            })
            .sum::<f64>()
            / (n - k);
        let n0 = (n - by_image
            .values()
            .map(|v| (v.len() as f64).powi(2))
            .sum::<f64>()
            / n)
            / (k - 1.0);
        let tau2 = ((between - within) / n0).max(0.0);
        out.between_sd = tau2.sqrt();
        out.within_sd = within.sqrt();
        if !(tau2 > 0.0 && within > 0.0 && tau2.is_finite() && within.is_finite()) {
            return out;
        }
        for (image, v) in by_image {
            let precision = v.len() as f64 / within + 1.0 / tau2;
            out.images.insert(
                image,
                ImageScale {
                    log_offset: v.iter().sum::<f64>() / within / precision,
                    variance: 1.0 / precision,
                },
            );
        }
        out
    }

    /// The image's offset; none known (a single-box dataset, no spread between images)
    /// is no offset and no uncertainty.
    pub fn image(&self, image_id: u64) -> ImageScale {
        self.images.get(&image_id).copied().unwrap_or_default()
    }
}

fn iou(a: &Box3D, b: &Box3D) -> f64 {
    let o = box_overlap(a, b);
    if o.iou.is_finite() {
        o.iou.clamp(0.0, 1.0)
    } else {
        0.0
    }
}

/// Expected IoU of the box with itself turned about its up axis by a uniform error up to
/// 45 degrees times the footprint's squareness to the fourth (the ratio of PCA's two
/// eigenvalues, squared: the major axis is unconstrained as they meet).
fn yaw_term(b: &Box3D) -> f64 {
    let [w, _, l] = b.dimensions_whl_m;
    let squareness = w.min(l) / w.max(l);
    if !squareness.is_finite() {
        return 0.0;
    }
    let largest = std::f64::consts::FRAC_PI_4 * squareness.powi(4);
    let sum: f64 = YAW_STEPS
        .iter()
        .map(|f| {
            let turn = Rotation3::from_axis_angle(&Vector3::y_axis(), f * largest);
            let turned = Box3D {
                cam_from_obj: b.cam_from_obj * turn,
                ..*b
            };
            iou(b, &turned)
        })
        .sum();
    sum / YAW_STEPS.len() as f64
}

/// The box's dataset score in [0, 1], given its image's scale offset: its own score, times
/// its IoU with itself rescaled about the camera by the offset's inverse (the IoU it keeps if
/// the offset is real), times the yaw term under the reference's PCA yaw.
pub fn dataset_score(facts: &BoxFacts, image: ImageScale, config: &PipelineConfig) -> f64 {
    let b = &facts.box_in_cam;
    let (_, own) = crate::box_quality(b, facts.mask_iou, facts.depth_residual, config);
    let scale = iou(b, &b.scaled_about_camera((-image.log_offset).exp()));
    let yaw = if config.min_area_yaw {
        1.0
    } else {
        yaw_term(b)
    };
    let score = own * scale * yaw;
    if score.is_finite() {
        score.clamp(0.0, 1.0)
    } else {
        0.0
    }
}

/// Every record's dataset score over all of them, in `diagnostics.dataset_score`, with the
/// image's estimated scale in `diagnostics.image_scale` (`factor` 1.2: its boxes look 20 %
/// too large). The record's `score` stays the box's own: measured on the quality table, the
/// dataset score as the export's score gains metric AP but loses more relative AP (README),
/// so it orders the review and is offered beside. A record without a valid camera box or
/// without diagnostics is left as it is.
pub fn rescore<'a>(
    annotations: impl IntoIterator<Item = &'a mut Annotation>,
    config: &PipelineConfig,
) {
    let mut records: Vec<(&mut Annotation, Option<BoxFacts>)> = annotations
        .into_iter()
        .map(|a| {
            let facts = BoxFacts::of(a);
            (a, facts)
        })
        .collect();
    let known: Vec<BoxFacts> = records.iter().filter_map(|(_, f)| *f).collect();
    let prior = ScalePrior::from_boxes(&known);
    for (a, f) in &mut records {
        if let Some(f) = f {
            apply(a, f, &prior, config);
        }
    }
}

/// One record's dataset score, against a prior built over its dataset, into its
/// diagnostics; with `calibrate_scale`, the box rescaled by its image's estimated scale.
pub fn apply(a: &mut Annotation, facts: &BoxFacts, prior: &ScalePrior, config: &PipelineConfig) {
    let image = prior.image(facts.image_id);
    let score = dataset_score(facts, image, config);
    let factor = image.log_offset.exp();
    let calibrated = config.calibrate_scale && calibrate(a, factor);
    if let Some(serde_json::Value::Object(d)) = a.diagnostics.as_mut() {
        d.insert("dataset_score".into(), serde_json::json!(score));
        d.insert(
            "image_scale".into(),
            serde_json::json!({
                "factor": factor,
                "log_sd": image.variance.sqrt(),
                "calibrated": calibrated,
            }),
        );
    }
}

/// Divides the box's size and distance by `factor` (its image's boxes look `factor` times
/// their categories' sizes): every point scaled about the camera centre, so the box
/// projects where it did. Whether it changed (a factor of 1, or one not finite and
/// positive, leaves it).
pub fn calibrate(a: &mut Annotation, factor: f64) -> bool {
    if !(factor.is_finite() && factor > 0.0) || factor == 1.0 {
        return false;
    }
    let s = 1.0 / factor;
    let scaled = |v: [f64; 3]| v.map(|c| c * s);
    a.center_cam = a.center_cam.map(scaled);
    a.dimensions = a.dimensions.map(scaled);
    a.bbox3D_cam = a.bbox3D_cam.map(scaled);
    true
}

/// The record's dataset score, when `rescore` or `apply` gave it one.
pub fn of(a: &Annotation) -> Option<f64> {
    a.diagnostics
        .as_ref()?
        .get("dataset_score")?
        .as_f64()
        .filter(|s| s.is_finite())
}

#[cfg(test)]
mod tests {
    use super::*;
    use la3d_geometry::Point3;
    use rand::{Rng, SeedableRng};

    fn boxed(image_id: u64, category_id: u64, scale: f64, whl: [f64; 3], z: f64) -> BoxFacts {
        let b = Box3D::new(
            Point3::new(0.3, 0.1, z),
            whl,
            Rotation3::from_axis_angle(&Vector3::y_axis(), 0.3),
        )
        .unwrap();
        BoxFacts {
            image_id,
            category_id,
            box_in_cam: b.scaled_about_camera(scale),
            mask_iou: 1.0,
            depth_residual: 0.0,
        }
    }

    /// Images whose boxes are all scaled by a known factor, with class spread.
    fn world(seed: u64, images: u64, spread: f64) -> (Vec<BoxFacts>, HashMap<u64, f64>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut boxes = Vec::new();
        let mut truth = HashMap::new();
        for image in 0..images {
            let log_scale: f64 = rng.gen_range(-0.3..0.3);
            truth.insert(image, log_scale);
            for k in 0..3 {
                let category = (image + k) % 4;
                let base = [0.5, 1.0, 2.0, 4.0][category as usize];
                let size = base * rng.gen_range(-spread..spread).exp();
                boxes.push(boxed(
                    image,
                    category,
                    log_scale.exp(),
                    [size * 0.4, size, size * 0.9],
                    6.0,
                ));
            }
        }
        (boxes, truth)
    }

    #[test]
    fn the_prior_finds_each_images_scale_from_its_sizes() {
        let seed = 7;
        let (boxes, truth) = world(seed, 200, 0.1);
        let prior = ScalePrior::from_boxes(&boxes);
        // Uniform in +-0.3 has sd 0.173; class spread uniform in +-0.1 has sd 0.058.
        assert!(
            (prior.between_sd - 0.173).abs() < 0.04,
            "seed {seed}: {prior:?}"
        );
        assert!(
            (prior.within_sd - 0.058).abs() < 0.02,
            "seed {seed}: {prior:?}"
        );
        let errors: Vec<f64> = truth
            .iter()
            .map(|(i, t)| (prior.image(*i).log_offset - t).abs())
            .collect();
        let mean_error = errors.iter().sum::<f64>() / errors.len() as f64;
        assert!(mean_error < 0.06, "seed {seed}: {mean_error}");
        // The posterior variance is what three boxes at that spread leave.
        let v = prior.image(0).variance;
        assert!(v > 0.0 && v < 0.058f64.powi(2) / 3.0 * 1.5, "{v}");
    }

    #[test]
    fn no_spread_between_images_is_no_offset() {
        // Every box at its class size give or take 10 %: the images differ no more than
        // their boxes do, so none gets an offset.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let sizes: Vec<BoxFacts> = (0..300)
            .map(|i| {
                let s: f64 = rng.gen_range(0.9..1.1);
                boxed(i / 3, i % 4, 1.0, [0.4 * s, s, 0.9 * s], 5.0)
            })
            .collect();
        let prior = ScalePrior::from_boxes(&sizes);
        assert_eq!(prior.image(0), ImageScale::default(), "seed 3: {prior:?}");
        assert_eq!(ScalePrior::from_boxes(&[]).image(1), ImageScale::default());
    }

    #[test]
    fn a_box_in_an_image_that_looks_too_large_scores_lower() {
        let config = PipelineConfig::default();
        let b = boxed(1, 0, 1.0, [0.6, 1.0, 1.8], 6.0);
        let right = dataset_score(&b, ImageScale::default(), &config);
        let off = dataset_score(
            &b,
            ImageScale {
                log_offset: 0.3,
                variance: 0.0,
            },
            &config,
        );
        assert!(off < right - 0.2, "{off} vs {right}");
        // With no uncertainty at all, an elongated box's score is one (its yaw term, for
        // a footprint ten times longer than wide, is 1 - 2e-4).
        let certain = PipelineConfig {
            metric_depth_relative_error: 0.0,
            ..PipelineConfig::default()
        };
        let elongated = boxed(1, 0, 1.0, [0.2, 1.0, 2.0], 6.0);
        let s = dataset_score(&elongated, ImageScale::default(), &certain);
        assert!((s - 1.0).abs() < 1e-3, "{s}");
        // The known answer of a scale alone: a unit cube at 6 m, scaled by 1.05 about the
        // camera, spans [5.775, 6.825] along the ray and holds the original across, so
        // they share 0.725 of [5.5, 6.5]: IoU 0.725 / (1 + 1.05^3 - 0.725).
        let cube = Box3D::new(Point3::new(0.0, 0.0, 6.0), [1.0; 3], Rotation3::identity()).unwrap();
        let known = 0.725 / (1.0 + 1.05f64.powi(3) - 0.725);
        assert!((iou(&cube, &cube.scaled_about_camera(1.05)) - known).abs() < 1e-9);
    }

    #[test]
    fn a_square_footprint_loses_to_an_elongated_one_under_pca() {
        let config = PipelineConfig {
            metric_depth_relative_error: 0.0,
            ..PipelineConfig::default()
        };
        let square = boxed(1, 0, 1.0, [1.0, 1.0, 1.0], 6.0);
        let long = boxed(1, 0, 1.0, [0.5, 1.0, 1.0], 6.0);
        let sq = dataset_score(&square, ImageScale::default(), &config);
        let lo = dataset_score(&long, ImageScale::default(), &config);
        assert!(sq < 0.95 && lo > sq, "{sq} {lo}");
        // A square turned by up to 45 degrees, uniformly: its IoU with itself falls to
        // sqrt(2) / 2 at 45 degrees (the octagon 2 (sqrt 2 - 1) over 2 minus it); the
        // four-point mean lies between.
        assert!(sq > std::f64::consts::FRAC_1_SQRT_2 && sq < 0.95, "{sq}");
        let min_area = PipelineConfig {
            min_area_yaw: true,
            ..config
        };
        let s = dataset_score(&square, ImageScale::default(), &min_area);
        assert!((s - 1.0).abs() < 1e-9, "{s}");
    }
}
