//! The LabelAny3D method from model outputs to boxes: the scene stage (metric depth and
//! intrinsics per image) and the object stage (pose by 2D-3D matches and PnP, metric scale
//! by depth ratios, an upright box), each ending in a box or a recorded reason.
//!
//! Model outputs come from precomputed artifacts (the layout `la3d synth` writes and the
//! README documents) or from model backends (`la3d-models`: ONNX, remote, built in), per
//! capability, as the run's models file says.

pub mod artifacts;
pub mod baseline;
pub mod crop;
pub mod dataset_score;
pub mod jobs;
pub mod matcher;
pub mod model_free;
pub mod priors;
pub mod run;

use la3d_formats::mask::Mask;
use la3d_geometry::boxfit::{fit_upright_box, BoxFitOptions, YawRule};
use la3d_geometry::depth_scale::median_depth_ratio_masked;
use la3d_geometry::frames::Similarity3;
use la3d_geometry::mesh::TriangleMesh;
use la3d_geometry::pnp::{solve_pnp_ransac, PnpRansacConfig};
use la3d_geometry::ransac::{fit_scale_ransac, ScaleFitMethod, ScaleRansacConfig};
use la3d_geometry::raster::{render, RenderOptions};
use la3d_geometry::sampling::sample_surface;
use la3d_geometry::{Box3D, DepthMap, PinholeCamera, Point2, Point3, Vector3};
use serde::{Deserialize, Serialize};

/// Which labeler makes the box.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// LabelAny3D: pose from 2D-3D matches, metric scale from depth ratios.
    #[default]
    Labelany3d,
    /// OVM3D-Det: lifted mask points, ground plane, size priors.
    Baseline,
    /// The paper's ensemble: the baseline for objects whose estimated visibility is below
    /// `ensemble_visibility`, LabelAny3D for the rest.
    Ensemble,
}

/// Settings of a run; every number of the reference is here.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PipelineConfig {
    pub method: Method,
    /// Estimated visibility below which the ensemble uses the baseline.
    pub ensemble_visibility: f64,
    /// Search the pose over headings even when 2D-3D matches exist (without matches the
    /// search is what runs anyway).
    pub model_free_pose: bool,
    /// Metric depth above this is not used for alignment (the reference: 400 m).
    pub max_metric_depth_m: f64,
    /// Every n-th valid pixel (in both directions) enters the alignment fit.
    pub alignment_stride: usize,
    /// `true`: the reference's scikit-learn procedure; `false`: one-point RANSAC.
    pub reference_alignment: bool,
    pub pnp_iterations: usize,
    pub pnp_threshold_px: f64,
    pub pnp_confidence: f64,
    /// Points sampled on the posed mesh for the box fit (the reference: 500).
    pub box_points: usize,
    /// `true`: minimum-area footprint yaw; `false`: the reference's PCA.
    pub min_area_yaw: bool,
    /// Assumed relative error of metric depth (one sigma), used by the score: a box whose
    /// extent along its viewing ray is small beside this error times its distance cannot
    /// be trusted, whatever its fit.
    pub metric_depth_relative_error: f64,
    pub seed: u64,
    /// Rescale each image's boxes by its scale offset as the dataset's boxes estimate it
    /// (`dataset_score::ScalePrior`: sizes against their categories, shrunk by how much
    /// the image's own boxes say), where the dataset is scored: the export, the review,
    /// `run::label_dataset`. A box keeps its projection (the scaling is about the camera).
    /// Off by default: it gains where images' scales are off (the synthetic realistic and
    /// hard worlds) and loses where they are not and the estimate is noise (a small clean
    /// world); README, "Scale calibration".
    pub calibrate_scale: bool,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            method: Method::Labelany3d,
            ensemble_visibility: 0.5,
            model_free_pose: false,
            max_metric_depth_m: 400.0,
            alignment_stride: 2,
            reference_alignment: false,
            pnp_iterations: 1000,
            pnp_threshold_px: 20.0,
            pnp_confidence: 0.99,
            box_points: 500,
            min_area_yaw: false,
            metric_depth_relative_error: 0.1,
            seed: 0,
            calibrate_scale: false,
        }
    }
}

/// Why an object got no box.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum Failure {
    NoMesh {
        message: String,
    },
    MeshInvalid {
        message: String,
    },
    NoMatches,
    PnpFailed {
        message: String,
    },
    NoMaskOverlap,
    BoxFailed {
        message: String,
    },
    /// The baseline's eroded mask kept too few points with depth.
    MaskTooSmall {
        pixels: usize,
    },
    NoPrior {
        category: String,
    },
    /// A model backend gave up or answered wrongly (see the message).
    ModelError {
        message: String,
    },
    /// An object's side file (matches, elevation) is there but wrong.
    ArtifactInvalid {
        message: String,
    },
}

impl Failure {
    pub fn code(&self) -> &'static str {
        match self {
            Failure::NoMesh { .. } => "no_mesh",
            Failure::MeshInvalid { .. } => "mesh_invalid",
            Failure::NoMatches => "no_matches",
            Failure::PnpFailed { .. } => "pnp_failed",
            Failure::NoMaskOverlap => "no_mask_overlap",
            Failure::BoxFailed { .. } => "box_failed",
            Failure::MaskTooSmall { .. } => "mask_too_small",
            Failure::NoPrior { .. } => "no_prior",
            Failure::ModelError { .. } => "model_error",
            Failure::ArtifactInvalid { .. } => "artifact_invalid",
        }
    }
}

/// The scene stage's output: what every object of the image shares.
#[derive(Debug, Clone)]
pub struct SceneGeometry {
    pub camera: PinholeCamera,
    /// Metric z-depth aligned to the image, metres.
    pub depth: DepthMap,
    /// Scale applied to the relative map (1 when an aligned map was given).
    pub alignment_scale: f64,
    /// Shift added after the scale, for relative maps right up to a scale and a shift (in
    /// depth, or in disparity for affine disparity); 0 otherwise.
    pub alignment_shift: f64,
    /// The ground (for the baseline and the pose search), found once per image.
    pub ground: Option<la3d_geometry::plane::Plane>,
}

/// Why a scene has no metric depth.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SceneError {
    #[error("neither an aligned depth map nor relative and metric depth")]
    NoDepth,
    #[error("depth alignment: {0}")]
    Scale(#[source] la3d_geometry::ransac::ScaleFitError),
    #[error("depth alignment (scale and shift): {0}")]
    ScaleAndShift(#[source] la3d_geometry::ransac::ScaleFitError),
}

/// Scene stage: an aligned depth map as given, or the relative map aligned to metric depth
/// by a robust fit: scale only for relative depth (the method's), scale and shift for maps
/// right up to both (`kind`: affine depth, or affine disparity fitted against 1 / metric).
pub fn scene_stage(
    camera: PinholeCamera,
    aligned: Option<DepthMap>,
    relative: Option<&DepthMap>,
    metric: Option<&DepthMap>,
    kind: la3d_models::RelativeKind,
    config: &PipelineConfig,
) -> Result<SceneGeometry, SceneError> {
    if let Some(depth) = aligned {
        return Ok(SceneGeometry {
            ground: baseline::ground_plane(&depth, &camera, config.seed),
            camera,
            depth,
            alignment_scale: 1.0,
            alignment_shift: 0.0,
        });
    }
    let (Some(rel), Some(met)) = (relative, metric) else {
        return Err(SceneError::NoDepth);
    };
    if kind != la3d_models::RelativeKind::Depth {
        return affine_scene(camera, rel, met, kind, config);
    }
    let (x, y) = alignment_pairs(rel, met, config, DepthMap::is_valid_value, |m| m);
    let fit = fit_scale_ransac(
        &x,
        &y,
        &ScaleRansacConfig {
            method: if config.reference_alignment {
                ScaleFitMethod::Reference
            } else {
                ScaleFitMethod::OnePoint {
                    relative_threshold: 0.1,
                }
            },
            seed: config.seed,
            ..Default::default()
        },
    )
    .map_err(SceneError::Scale)?;
    let depth = scaled_depth(rel, fit.scale);
    Ok(SceneGeometry {
        ground: baseline::ground_plane(&depth, &camera, config.seed),
        camera,
        depth,
        alignment_scale: fit.scale,
        alignment_shift: 0.0,
    })
}

/// The pixels (every `alignment_stride`-th) where the relative value passes `usable` and
/// the metric depth is valid and nearer than `max_metric_depth_m`: the relative values and
/// `target` of the metric ones.
fn alignment_pairs(
    rel: &DepthMap,
    met: &DepthMap,
    config: &PipelineConfig,
    usable: fn(f32) -> bool,
    target: impl Fn(f64) -> f64,
) -> (Vec<f64>, Vec<f64>) {
    let (w, h) = (rel.width as usize, rel.height as usize);
    let (mut x, mut y) = (Vec::new(), Vec::new());
    let stride = config.alignment_stride.max(1);
    for row in (0..h).step_by(stride) {
        for col in (0..w).step_by(stride) {
            let i = row * w + col;
            let (r, m) = (rel.values_m[i], met.values_m[i]);
            if usable(r) && DepthMap::is_valid_value(m) && f64::from(m) < config.max_metric_depth_m
            {
                x.push(f64::from(r));
                y.push(target(f64::from(m)));
            }
        }
    }
    (x, y)
}

/// A relative map right up to a scale and a shift, aligned to metric depth: `metric = s r +
/// t` (affine depth) or `1 / metric = s r + t` (affine disparity), fitted robustly on the
/// pixels both maps hold (every `alignment_stride`-th), then applied to every pixel; a
/// pixel whose aligned depth is not positive is invalid.
fn affine_scene(
    camera: PinholeCamera,
    rel: &DepthMap,
    met: &DepthMap,
    kind: la3d_models::RelativeKind,
    config: &PipelineConfig,
) -> Result<SceneGeometry, SceneError> {
    let disparity = kind == la3d_models::RelativeKind::AffineDisparity;
    let target = |m: f64| if disparity { 1.0 / m } else { m };
    let (x, y) = alignment_pairs(rel, met, config, f32::is_finite, target);
    let fit = la3d_geometry::ransac::fit_affine_ransac(&x, &y, 200, 0.1, config.seed)
        .map_err(SceneError::ScaleAndShift)?;
    let values_m = rel
        .values_m
        .iter()
        .map(|r| {
            let v = fit.scale * f64::from(*r) + fit.shift;
            let z = target(v);
            if r.is_finite() && z.is_finite() && z > 0.0 {
                z as f32
            } else {
                DepthMap::INVALID
            }
        })
        .collect();
    let depth = DepthMap {
        width: rel.width,
        height: rel.height,
        values_m,
    };
    Ok(SceneGeometry {
        ground: baseline::ground_plane(&depth, &camera, config.seed),
        camera,
        depth,
        alignment_scale: fit.scale,
        alignment_shift: fit.shift,
    })
}

/// Wall-clock time of each part of the object stage's geometry, milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StageTimes {
    /// The pose: PnP with RANSAC and refinement, or the heading search.
    pub pose: f64,
    /// Rendering at unit scale, the depth ratio and the mask and depth checks.
    pub scale: f64,
    /// Surface sampling and the box fit.
    pub box_fit: f64,
}

impl StageTimes {
    pub fn total(&self) -> f64 {
        self.pose + self.scale + self.box_fit
    }
}

/// Per-box quality measurements, stored with the box.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Diagnostics {
    /// How the pose was found: `matches` (PnP) or `model_free` (heading search).
    pub pose: &'static str,
    pub pnp_inliers: usize,
    pub pnp_inlier_ratio: f64,
    pub reprojection_rmse_px: f64,
    pub mask_iou: f64,
    /// Median of |real - rendered| / real over the mask overlap.
    pub depth_residual: f64,
    pub metric_scale: f64,
    /// `L / (L + sigma d)`: the box's extent L along its viewing ray against the depth
    /// uncertainty at its distance d; the IoU a box can keep under a metric-depth error.
    pub depth_term: f64,
    /// In [0, 1], higher is better: `depth_term`, times `L / (L + depth_residual d)` (the
    /// measured depth disagreement against the box's extent), cut down when the rendered
    /// mask agrees poorly with the observed one (`min(1, mask_iou / 0.5)`).
    pub score: f64,
    pub stage_ms: StageTimes,
}

#[derive(Debug, Clone)]
pub struct ObjectResult {
    pub box_in_cam: Box3D,
    pub cam_from_mesh: Similarity3,
    pub diagnostics: Diagnostics,
}

pub(crate) fn mask_iou(a: &[bool], b: &[bool]) -> f64 {
    let (mut inter, mut union) = (0usize, 0usize);
    for (x, y) in a.iter().zip(b) {
        inter += usize::from(*x && *y);
        union += usize::from(*x || *y);
    }
    if union == 0 {
        0.0
    } else {
        inter as f64 / union as f64
    }
}

/// Object stage with precomputed 2D-3D matches (`u, v, X, Y, Z` rows: original-image
/// pixels and mesh-frame points): PnP with RANSAC, metric scale by the median depth ratio
/// over the observed and rendered masks, and an upright box from surface samples.
pub fn object_stage_with_matches(
    scene: &SceneGeometry,
    mesh: &TriangleMesh,
    matches: &[[f64; 5]],
    observed: &Mask,
    config: &PipelineConfig,
) -> Result<ObjectResult, Failure> {
    mesh.validate().map_err(|e| Failure::MeshInvalid {
        message: e.to_string(),
    })?;
    if matches.len() < 6 {
        return Err(Failure::NoMatches);
    }
    let pixels: Vec<Point2<f64>> = matches.iter().map(|m| Point2::new(m[0], m[1])).collect();
    let points: Vec<Point3<f64>> = matches
        .iter()
        .map(|m| Point3::new(m[2], m[3], m[4]))
        .collect();
    let started = std::time::Instant::now();
    let pnp = solve_pnp_ransac(
        &points,
        &pixels,
        &scene.camera,
        &PnpRansacConfig {
            max_iterations: config.pnp_iterations,
            reprojection_threshold_px: config.pnp_threshold_px,
            confidence: config.pnp_confidence,
            seed: config.seed,
            ..Default::default()
        },
    )
    .map_err(|e| Failure::PnpFailed {
        message: e.to_string(),
    })?;
    let pnp_ms = started.elapsed().as_secs_f64() * 1e3;
    let scale_started = std::time::Instant::now();
    let unit = Similarity3::from_isometry(pnp.cam_from_obj, 1.0);
    let options = RenderOptions {
        shade: false,
        ..Default::default()
    };
    let rendered = render(mesh, &scene.camera, &unit, &options);
    let (scale, used) = median_depth_ratio_masked(
        &scene.depth,
        &rendered.depth,
        &observed.bits,
        &rendered.mask,
    )
    .map_err(|_| Failure::NoMaskOverlap)?;
    if used == 0 || !(scale.is_finite() && scale > 0.0) {
        return Err(Failure::NoMaskOverlap);
    }
    // Scaling about the camera centre keeps the projection, so the pose stays valid.
    let cam_from_mesh = Similarity3::from_scaling(scale) * unit;
    // The metric pose renders the same mask with every depth times `scale`, so the unit
    // render serves for the checks too.
    let mask_iou = mask_iou(&rendered.mask, &observed.bits);
    let depth_residual = depth_residual(&rendered.depth, &scene.depth, &observed.bits, scale);

    let scale_ms = scale_started.elapsed().as_secs_f64() * 1e3;
    let box_started = std::time::Instant::now();
    let box_in_cam = box_of_posed_mesh(mesh, &cam_from_mesh, config)?;
    let (depth_term, score) = box_quality(&box_in_cam, mask_iou, depth_residual, config);
    let box_ms = box_started.elapsed().as_secs_f64() * 1e3;
    Ok(ObjectResult {
        box_in_cam,
        cam_from_mesh,
        diagnostics: Diagnostics {
            pose: "matches",
            pnp_inliers: pnp.inliers.len(),
            pnp_inlier_ratio: pnp.inlier_ratio(matches.len()),
            reprojection_rmse_px: pnp.inlier_rmse_px,
            mask_iou,
            depth_residual,
            metric_scale: scale,
            depth_term,
            score,
            stage_ms: StageTimes {
                pose: pnp_ms,
                scale: scale_ms,
                box_fit: box_ms,
            },
        },
    })
}

/// The box's `(depth_term, score)`: `depth_term = L / (L + sigma d)`, the box's extent L
/// along its viewing ray against the assumed depth uncertainty at its distance d; the score
/// is that, times the same ratio with the measured disagreement in place of the assumed
/// one (`L / (L + r d)`, r the depth residual: the metres by which the posed mesh and the
/// depth differ, against the box's extent), cut down when the rendered mask agrees poorly
/// with the observed one.
pub(crate) fn box_quality(
    box_in_cam: &Box3D,
    mask_iou: f64,
    depth_residual: f64,
    config: &PipelineConfig,
) -> (f64, f64) {
    // Measured on the realistic synthetic world (200 images): the depth term ranks boxes
    // by their true IoU with Spearman 0.56, where inlier ratio, mask IoU and depth
    // residual alone rank them at -0.28 to 0.04 (the dominant errors, a global
    // metric-depth scale and mesh distortion, leave no trace in them). The residual's
    // ratio adds to it on the worlds `la3d score-study` draws, most against the relative
    // IoU (README).
    let corners = box_in_cam.corners();
    let distance = box_in_cam.center_in_cam.coords.norm();
    let ray = box_in_cam.center_in_cam.coords / distance.max(f64::MIN_POSITIVE);
    let along: Vec<f64> = corners.iter().map(|c| c.coords.dot(&ray)).collect();
    let extent = along.iter().copied().fold(f64::MIN, f64::max)
        - along.iter().copied().fold(f64::MAX, f64::min);
    let ratio = |sigma: f64| extent / (extent + sigma * distance).max(f64::MIN_POSITIVE);
    let depth_term = ratio(config.metric_depth_relative_error);
    let residual = if depth_residual.is_finite() {
        depth_residual.max(0.0)
    } else {
        1.0
    };
    let score = (depth_term * ratio(residual) * (mask_iou / 0.5).min(1.0)).clamp(0.0, 1.0);
    (depth_term, if score.is_finite() { score } else { 0.0 })
}

/// The upright box of a posed mesh: surface samples in the camera frame, up along the
/// mesh's +Y, yaw by the run's rule.
pub(crate) fn box_of_posed_mesh(
    mesh: &TriangleMesh,
    cam_from_mesh: &Similarity3,
    config: &PipelineConfig,
) -> Result<Box3D, Failure> {
    let samples = sample_surface(mesh, config.box_points.max(4), config.seed);
    let points_in_cam: Vec<Point3<f64>> = samples.iter().map(|s| cam_from_mesh * s.point).collect();
    let up = cam_from_mesh.isometry.rotation * Vector3::y();
    fit_upright_box(
        &points_in_cam,
        &up,
        &BoxFitOptions {
            yaw: if config.min_area_yaw {
                YawRule::MinAreaFootprint
            } else {
                YawRule::Pca
            },
            ..Default::default()
        },
    )
    .map_err(|e| Failure::BoxFailed {
        message: e.to_string(),
    })
}

/// A depth map times a scale, invalid values kept invalid.
pub(crate) fn scaled_depth(depth: &DepthMap, scale: f64) -> DepthMap {
    DepthMap {
        width: depth.width,
        height: depth.height,
        values_m: depth
            .values_m
            .iter()
            .map(|v| {
                if DepthMap::is_valid_value(*v) {
                    (f64::from(*v) * scale) as f32
                } else {
                    DepthMap::INVALID
                }
            })
            .collect(),
    }
}

/// Median of |observed - scale * rendered| / observed over the mask where both depths are
/// valid (1 when there is no such pixel).
pub(crate) fn depth_residual(
    rendered: &DepthMap,
    observed: &DepthMap,
    mask: &[bool],
    scale: f64,
) -> f64 {
    let mut residuals: Vec<f64> = rendered
        .values_m
        .iter()
        .zip(&observed.values_m)
        .zip(mask)
        .filter(|((r, d), m)| **m && DepthMap::is_valid_value(**r) && DepthMap::is_valid_value(**d))
        .map(|((r, d), _)| ((f64::from(*d) - scale * f64::from(*r)) / f64::from(*d)).abs())
        .collect();
    la3d_geometry::ransac::median(&mut residuals).unwrap_or(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use la3d_geometry::{Point3, Rotation3};

    #[test]
    fn the_score_is_the_depth_term_times_the_residuals_ratio_and_the_mask() {
        // A unit cube 9.5 m straight ahead: its extent along the ray is 1 m, at distance
        // 9.5 m. The depth term is 1 / (1 + 0.1 * 9.5); a residual of 2 % gives
        // 1 / (1 + 0.02 * 9.5); a mask IoU of 0.4 cuts by 0.8.
        let b = Box3D::new(Point3::new(0.0, 0.0, 9.5), [1.0; 3], Rotation3::identity()).unwrap();
        let config = PipelineConfig::default();
        let (depth_term, score) = box_quality(&b, 1.0, 0.0, &config);
        assert!((depth_term - 1.0 / 1.95).abs() < 1e-12, "{depth_term}");
        assert!((score - depth_term).abs() < 1e-12);
        let (_, with_residual) = box_quality(&b, 1.0, 0.02, &config);
        assert!(
            (with_residual - depth_term / 1.19).abs() < 1e-12,
            "{with_residual}"
        );
        let (_, both) = box_quality(&b, 0.4, 0.02, &config);
        assert!((both - 0.8 * depth_term / 1.19).abs() < 1e-12, "{both}");
        // A residual that is not a number trusts nothing of the depth.
        let (_, unknown) = box_quality(&b, 1.0, f64::NAN, &config);
        assert!((unknown - depth_term / 10.5).abs() < 1e-12, "{unknown}");
    }
}
