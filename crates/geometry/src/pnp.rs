//! Perspective-n-Point: camera-from-object pose from 3D-2D correspondences.
//!
//! - [`solve_epnp`]: EPnP (Lepetit, Moreno-Noguer, Fua 2009) with the three beta
//!   approximations and Gauss-Newton on the betas, as OpenCV implements it; it needs 4 or
//!   more points and is the minimal solver inside RANSAC.
//! - [`refine_pose`]: Levenberg-Marquardt on the reprojection error over SE(3), with an
//!   optional Huber loss.
//! - [`solve_pnp_ransac`]: RANSAC with the reference's defaults (1000 iterations, 20 px,
//!   confidence 0.99), MSAC scoring, adaptive stopping, then refinement on the inliers.
//!
//! Why hand-written rather than a crate: the refinement needs a robust loss and an inlier
//! re-selection to stay accurate with the loose 20 px threshold on objects only a few tens
//! of pixels wide, which none of the crates offered.

use nalgebra::{
    DMatrix, Matrix3, Matrix6, Point2, Point3, Rotation3, SMatrix, SVector, Vector3, Vector6,
};
use rand::seq::index::sample;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use thiserror::Error;

use crate::camera::PinholeCamera;
use crate::frames::{rigid, Rigid3};

#[derive(Debug, Error, Clone, PartialEq)]
pub enum PnpError {
    #[error("object points and pixels differ in count ({points} and {pixels})")]
    LengthMismatch { points: usize, pixels: usize },
    #[error("need at least {needed} correspondences, got {got}")]
    TooFewPoints { needed: usize, got: usize },
    #[error("a correspondence is not finite (index {0})")]
    NonFinite(usize),
    #[error("the points are degenerate (coincident or collinear)")]
    Degenerate,
    #[error("RANSAC found no pose with at least {needed} inliers (best had {best})")]
    NoConsensus { needed: usize, best: usize },
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PnpRansacConfig {
    pub max_iterations: usize,
    pub reprojection_threshold_px: f64,
    pub confidence: f64,
    /// Correspondences per RANSAC hypothesis (at least 5: EPnP's beta approximations are
    /// exact from 5 points; OpenCV uses 5 too).
    pub sample_size: usize,
    /// Fewest inliers a pose must have to be returned.
    pub min_inliers: usize,
    /// Refine on the inliers with a Huber loss and re-select inliers at a threshold set
    /// from the residuals' spread; `false` keeps OpenCV's plain least squares refinement.
    pub robust_refinement: bool,
    pub seed: u64,
}

impl Default for PnpRansacConfig {
    fn default() -> Self {
        Self {
            max_iterations: 1000,
            reprojection_threshold_px: 20.0,
            confidence: 0.99,
            sample_size: 5,
            min_inliers: 6,
            robust_refinement: true,
            seed: 0,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct PnpSolution {
    pub cam_from_obj: Rigid3,
    /// Indices of the correspondences within the threshold at the final pose.
    pub inliers: Vec<usize>,
    /// RMS reprojection error over `inliers`, pixels.
    pub inlier_rmse_px: f64,
    pub iterations: usize,
}

impl PnpSolution {
    pub fn inlier_ratio(&self, total: usize) -> f64 {
        if total == 0 {
            0.0
        } else {
            self.inliers.len() as f64 / total as f64
        }
    }
}

fn check_input(
    points: &[Point3<f64>],
    pixels: &[Point2<f64>],
    needed: usize,
) -> Result<(), PnpError> {
    if points.len() != pixels.len() {
        return Err(PnpError::LengthMismatch {
            points: points.len(),
            pixels: pixels.len(),
        });
    }
    if points.len() < needed {
        return Err(PnpError::TooFewPoints {
            needed,
            got: points.len(),
        });
    }
    for (i, (p, q)) in points.iter().zip(pixels).enumerate() {
        if !(p.iter().all(|v| v.is_finite()) && q.iter().all(|v| v.is_finite())) {
            return Err(PnpError::NonFinite(i));
        }
    }
    Ok(())
}

/// Reprojection error in pixels of one correspondence (infinite behind the camera).
#[inline]
pub fn reprojection_error_px(
    camera: &PinholeCamera,
    cam_from_obj: &Rigid3,
    point_in_obj: &Point3<f64>,
    pixel: &Point2<f64>,
) -> f64 {
    let p = cam_from_obj * point_in_obj;
    if p.z <= 0.0 {
        return f64::INFINITY;
    }
    (camera.project_unchecked(&p) - pixel).norm()
}

/// EPnP on all given correspondences (at least 4, not coplanar). With exactly 4 the
/// null space is 4-dimensional and the result is only approximate; use 5 or more.
pub fn solve_epnp(
    points_in_obj: &[Point3<f64>],
    pixels: &[Point2<f64>],
    camera: &PinholeCamera,
) -> Result<Rigid3, PnpError> {
    check_input(points_in_obj, pixels, 4)?;
    let idx: Vec<usize> = (0..points_in_obj.len()).collect();
    epnp_indexed(points_in_obj, pixels, camera, &idx).ok_or(PnpError::Degenerate)
}

/// The six pairs of control points whose distances EPnP preserves.
const PAIRS: [(usize, usize); 6] = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)];

fn epnp_indexed(
    points: &[Point3<f64>],
    pixels: &[Point2<f64>],
    camera: &PinholeCamera,
    idx: &[usize],
) -> Option<Rigid3> {
    let n = idx.len();
    // Control points: centroid plus the principal directions scaled by their spread.
    let c0 = idx.iter().map(|&i| points[i].coords).sum::<Vector3<f64>>() / n as f64;
    let mut cov = Matrix3::zeros();
    for &i in idx {
        let d = points[i].coords - c0;
        cov += d * d.transpose();
    }
    let eig = cov.symmetric_eigen();
    let mut cw = [c0; 4];
    for k in 0..3 {
        let scale = (eig.eigenvalues[k] / n as f64).max(0.0).sqrt();
        cw[k + 1] = c0 + eig.eigenvectors.column(k) * scale;
    }
    let basis = Matrix3::from_columns(&[cw[1] - c0, cw[2] - c0, cw[3] - c0]);
    let basis_inv = basis.try_inverse()?;
    let alphas: Vec<[f64; 4]> = idx
        .iter()
        .map(|&i| {
            let a = basis_inv * (points[i].coords - c0);
            [1.0 - a.x - a.y - a.z, a.x, a.y, a.z]
        })
        .collect();

    // M^T M accumulated directly (12x12) instead of forming the 2n x 12 matrix.
    let mut mtm = SMatrix::<f64, 12, 12>::zeros();
    for (k, &i) in idx.iter().enumerate() {
        let (u, v) = (pixels[i].x, pixels[i].y);
        let mut r1 = SVector::<f64, 12>::zeros();
        let mut r2 = SVector::<f64, 12>::zeros();
        for j in 0..4 {
            let a = alphas[k][j];
            r1[3 * j] = a * camera.fx;
            r1[3 * j + 2] = a * (camera.cx - u);
            r2[3 * j + 1] = a * camera.fy;
            r2[3 * j + 2] = a * (camera.cy - v);
        }
        mtm += r1 * r1.transpose() + r2 * r2.transpose();
    }
    let eig = mtm.symmetric_eigen();
    let mut order: Vec<usize> = (0..12).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let v: [SVector<f64, 12>; 4] = [0, 1, 2, 3].map(|k| eig.eigenvectors.column(order[k]).into());

    // L (6x10) and rho (6): distance constraints between control points.
    let mut l = SMatrix::<f64, 6, 10>::zeros();
    let mut rho = SVector::<f64, 6>::zeros();
    for (r, &(a, b)) in PAIRS.iter().enumerate() {
        let dv: [Vector3<f64>; 4] = v.map(|vk| {
            Vector3::new(
                vk[3 * a] - vk[3 * b],
                vk[3 * a + 1] - vk[3 * b + 1],
                vk[3 * a + 2] - vk[3 * b + 2],
            )
        });
        let row = [
            dv[0].dot(&dv[0]),
            2.0 * dv[0].dot(&dv[1]),
            dv[1].dot(&dv[1]),
            2.0 * dv[0].dot(&dv[2]),
            2.0 * dv[1].dot(&dv[2]),
            dv[2].dot(&dv[2]),
            2.0 * dv[0].dot(&dv[3]),
            2.0 * dv[1].dot(&dv[3]),
            2.0 * dv[2].dot(&dv[3]),
            dv[3].dot(&dv[3]),
        ];
        for (c, value) in row.iter().enumerate() {
            l[(r, c)] = *value;
        }
        rho[r] = (cw[a] - cw[b]).norm_squared();
    }

    let candidates = [
        betas_approx_1(&l, &rho),
        betas_approx_2(&l, &rho),
        betas_approx_3(&l, &rho),
    ];
    let mut best: Option<(f64, Rigid3)> = None;
    for betas in candidates.into_iter().flatten() {
        let betas = gauss_newton_betas(&l, &rho, betas);
        let Some(pose) = pose_from_betas(&betas, &v, &alphas, points, idx) else {
            continue;
        };
        let err: f64 = idx
            .iter()
            .map(|&i| reprojection_error_px(camera, &pose, &points[i], &pixels[i]))
            .sum::<f64>()
            / n as f64;
        if err.is_finite() && best.as_ref().is_none_or(|(e, _)| err < *e) {
            best = Some((err, pose));
        }
    }
    best.map(|(_, pose)| pose)
}

fn lstsq(a: DMatrix<f64>, b: &SVector<f64, 6>) -> Option<Vec<f64>> {
    let svd = a.svd(true, true);
    let rhs = DMatrix::from_column_slice(6, 1, b.as_slice());
    let x = svd.solve(&rhs, 1e-12).ok()?;
    Some(x.iter().copied().collect())
}

fn columns(l: &SMatrix<f64, 6, 10>, cols: &[usize]) -> DMatrix<f64> {
    DMatrix::from_fn(6, cols.len(), |r, c| l[(r, cols[c])])
}

fn betas_approx_1(l: &SMatrix<f64, 6, 10>, rho: &SVector<f64, 6>) -> Option<[f64; 4]> {
    let b = lstsq(columns(l, &[0, 1, 3, 6]), rho)?;
    if b[0] == 0.0 {
        return None;
    }
    Some(if b[0] < 0.0 {
        let b0 = (-b[0]).sqrt();
        [b0, -b[1] / b0, -b[2] / b0, -b[3] / b0]
    } else {
        let b0 = b[0].sqrt();
        [b0, b[1] / b0, b[2] / b0, b[3] / b0]
    })
}

fn first_two_betas(b: &[f64]) -> [f64; 2] {
    let (mut b0, b1);
    if b[0] < 0.0 {
        b0 = (-b[0]).sqrt();
        b1 = if b[2] < 0.0 { (-b[2]).sqrt() } else { 0.0 };
    } else {
        b0 = b[0].sqrt();
        b1 = if b[2] > 0.0 { b[2].sqrt() } else { 0.0 };
    }
    if b[1] < 0.0 {
        b0 = -b0;
    }
    [b0, b1]
}

fn betas_approx_2(l: &SMatrix<f64, 6, 10>, rho: &SVector<f64, 6>) -> Option<[f64; 4]> {
    let b = lstsq(columns(l, &[0, 1, 2]), rho)?;
    let [b0, b1] = first_two_betas(&b);
    Some([b0, b1, 0.0, 0.0])
}

fn betas_approx_3(l: &SMatrix<f64, 6, 10>, rho: &SVector<f64, 6>) -> Option<[f64; 4]> {
    let b = lstsq(columns(l, &[0, 1, 2, 3, 4]), rho)?;
    let [b0, b1] = first_two_betas(&b);
    let b2 = if b0 != 0.0 { b[3] / b0 } else { 0.0 };
    Some([b0, b1, b2, 0.0])
}

fn gauss_newton_betas(l: &SMatrix<f64, 6, 10>, rho: &SVector<f64, 6>, mut b: [f64; 4]) -> [f64; 4] {
    for _ in 0..5 {
        let mut a = SMatrix::<f64, 6, 4>::zeros();
        let mut r = SVector::<f64, 6>::zeros();
        for i in 0..6 {
            let li = |k: usize| l[(i, k)];
            a[(i, 0)] = 2.0 * li(0) * b[0] + li(1) * b[1] + li(3) * b[2] + li(6) * b[3];
            a[(i, 1)] = li(1) * b[0] + 2.0 * li(2) * b[1] + li(4) * b[2] + li(7) * b[3];
            a[(i, 2)] = li(3) * b[0] + li(4) * b[1] + 2.0 * li(5) * b[2] + li(8) * b[3];
            a[(i, 3)] = li(6) * b[0] + li(7) * b[1] + li(8) * b[2] + 2.0 * li(9) * b[3];
            let products = [
                b[0] * b[0],
                b[0] * b[1],
                b[1] * b[1],
                b[0] * b[2],
                b[1] * b[2],
                b[2] * b[2],
                b[0] * b[3],
                b[1] * b[3],
                b[2] * b[3],
                b[3] * b[3],
            ];
            r[i] = rho[i] - (0..10).map(|k| li(k) * products[k]).sum::<f64>();
        }
        let Ok(dx) = a.svd(true, true).solve(&r, 1e-12) else {
            break;
        };
        for k in 0..4 {
            b[k] += dx[k];
        }
    }
    b
}

fn pose_from_betas(
    betas: &[f64; 4],
    v: &[SVector<f64, 12>; 4],
    alphas: &[[f64; 4]],
    points: &[Point3<f64>],
    idx: &[usize],
) -> Option<Rigid3> {
    let x: SVector<f64, 12> = v[0] * betas[0] + v[1] * betas[1] + v[2] * betas[2] + v[3] * betas[3];
    let cc: [Vector3<f64>; 4] =
        [0, 1, 2, 3].map(|j| Vector3::new(x[3 * j], x[3 * j + 1], x[3 * j + 2]));
    let mut pc: Vec<Vector3<f64>> = alphas
        .iter()
        .map(|a| cc[0] * a[0] + cc[1] * a[1] + cc[2] * a[2] + cc[3] * a[3])
        .collect();
    if pc.first()?.z < 0.0 {
        for p in &mut pc {
            *p = -*p;
        }
    }
    let pw: Vec<Vector3<f64>> = idx.iter().map(|&i| points[i].coords).collect();
    kabsch(&pw, &pc)
}

/// Rigid `b_from_a` minimising `Σ |b_i - (R a_i + t)|²`.
fn kabsch(a: &[Vector3<f64>], b: &[Vector3<f64>]) -> Option<Rigid3> {
    let n = a.len() as f64;
    let ca = a.iter().sum::<Vector3<f64>>() / n;
    let cb = b.iter().sum::<Vector3<f64>>() / n;
    let mut h = Matrix3::zeros();
    for (p, q) in a.iter().zip(b) {
        h += (q - cb) * (p - ca).transpose();
    }
    let svd = h.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let d = (u * v_t).determinant().signum();
    let r = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * v_t;
    if !r.iter().all(|x| x.is_finite()) {
        return None;
    }
    let rotation = Rotation3::from_matrix_unchecked(r);
    Some(rigid(rotation, cb - rotation * ca))
}

/// Options of [`refine_pose`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineOptions {
    pub max_iterations: usize,
    /// Huber threshold in pixels; `None` for plain least squares.
    pub huber_px: Option<f64>,
}

impl Default for RefineOptions {
    fn default() -> Self {
        Self {
            max_iterations: 30,
            huber_px: None,
        }
    }
}

fn robust_cost(
    camera: &PinholeCamera,
    pose: &Rigid3,
    points: &[Point3<f64>],
    pixels: &[Point2<f64>],
    idx: &[usize],
    huber: Option<f64>,
) -> f64 {
    idx.iter()
        .map(|&i| {
            let e = reprojection_error_px(camera, pose, &points[i], &pixels[i]);
            match huber {
                Some(k) if e > k => k * (2.0 * e - k),
                _ => e * e,
            }
        })
        .sum()
}

/// Levenberg-Marquardt refinement of `cam_from_obj` on the given correspondences, with a
/// left-multiplied rotation increment and an analytic Jacobian.
pub fn refine_pose(
    camera: &PinholeCamera,
    initial: &Rigid3,
    points: &[Point3<f64>],
    pixels: &[Point2<f64>],
    idx: &[usize],
    options: &RefineOptions,
) -> Rigid3 {
    let mut pose = *initial;
    let mut cost = robust_cost(camera, &pose, points, pixels, idx, options.huber_px);
    let mut lambda = 1e-3;
    for _ in 0..options.max_iterations {
        let mut jtj = Matrix6::<f64>::zeros();
        let mut jtr = Vector6::<f64>::zeros();
        for &i in idx {
            let pc = pose * points[i];
            if pc.z <= 1e-9 {
                continue;
            }
            let proj = camera.project_unchecked(&pc);
            let r = proj - pixels[i];
            let e = r.norm();
            let w = match options.huber_px {
                Some(k) if e > k => k / e,
                _ => 1.0,
            };
            let iz = 1.0 / pc.z;
            let du_dp = SMatrix::<f64, 2, 3>::new(
                camera.fx * iz,
                0.0,
                -camera.fx * pc.x * iz * iz,
                0.0,
                camera.fy * iz,
                -camera.fy * pc.y * iz * iz,
            );
            // d(pc)/d(omega) for pc = exp(omega) R p + t is -[R p]x; d(pc)/dt = I.
            let rp = pc.coords - pose.translation.vector;
            let skew = Matrix3::new(0.0, -rp.z, rp.y, rp.z, 0.0, -rp.x, -rp.y, rp.x, 0.0);
            let mut j = SMatrix::<f64, 2, 6>::zeros();
            j.fixed_view_mut::<2, 3>(0, 0).copy_from(&(du_dp * -skew));
            j.fixed_view_mut::<2, 3>(0, 3).copy_from(&du_dp);
            jtj += j.transpose() * j * w;
            jtr += j.transpose() * r * w;
        }
        let mut improved = false;
        // A few damping increases, then give up: at the optimum every step fails and each
        // try costs a pass over the points.
        for _ in 0..4 {
            let mut damped = jtj;
            for k in 0..6 {
                damped[(k, k)] += lambda * (1.0 + jtj[(k, k)]);
            }
            let Some(delta) = damped.cholesky().map(|c| c.solve(&(-jtr))) else {
                lambda *= 10.0;
                continue;
            };
            let omega = Vector3::new(delta[0], delta[1], delta[2]);
            let dr = Rotation3::new(omega);
            let candidate = rigid(
                dr * pose.rotation,
                pose.translation.vector + Vector3::new(delta[3], delta[4], delta[5]),
            );
            let new_cost = robust_cost(camera, &candidate, points, pixels, idx, options.huber_px);
            if new_cost < cost {
                let step_small = omega.norm() < 1e-10
                    && Vector3::new(delta[3], delta[4], delta[5]).norm()
                        < 1e-10 * (1.0 + pose.translation.vector.norm());
                let converged = (cost - new_cost) <= 1e-10 * cost || step_small;
                pose = candidate;
                cost = new_cost;
                lambda = (lambda * 0.1).max(1e-12);
                improved = !converged;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    pose
}

fn inliers_at(
    camera: &PinholeCamera,
    pose: &Rigid3,
    points: &[Point3<f64>],
    pixels: &[Point2<f64>],
    threshold: f64,
) -> Vec<usize> {
    (0..points.len())
        .filter(|&i| reprojection_error_px(camera, pose, &points[i], &pixels[i]) <= threshold)
        .collect()
}

fn rmse(
    camera: &PinholeCamera,
    pose: &Rigid3,
    points: &[Point3<f64>],
    pixels: &[Point2<f64>],
    idx: &[usize],
) -> f64 {
    if idx.is_empty() {
        return f64::INFINITY;
    }
    let s: f64 = idx
        .iter()
        .map(|&i| reprojection_error_px(camera, pose, &points[i], &pixels[i]).powi(2))
        .sum();
    (s / idx.len() as f64).sqrt()
}

/// RANSAC PnP; see the module documentation.
pub fn solve_pnp_ransac(
    points_in_obj: &[Point3<f64>],
    pixels: &[Point2<f64>],
    camera: &PinholeCamera,
    config: &PnpRansacConfig,
) -> Result<PnpSolution, PnpError> {
    let sample_size = config.sample_size.max(5);
    check_input(points_in_obj, pixels, sample_size.max(config.min_inliers))?;
    let n = points_in_obj.len();
    let thr = config.reprojection_threshold_px;
    let thr2 = thr * thr;
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);

    let mut best: Option<(f64, usize, Rigid3)> = None;
    let mut max_iterations = config.max_iterations;
    let mut iterations = 0;
    while iterations < max_iterations {
        iterations += 1;
        let subset: Vec<usize> = sample(&mut rng, n, sample_size).into_vec();
        let Some(pose) = epnp_indexed(points_in_obj, pixels, camera, &subset) else {
            continue;
        };
        // MSAC: inliers cost their squared error, outliers the threshold.
        let mut score = 0.0;
        let mut count = 0;
        for i in 0..n {
            let pc = pose * points_in_obj[i];
            let e2 = if pc.z > 0.0 {
                (camera.project_unchecked(&pc) - pixels[i]).norm_squared()
            } else {
                f64::INFINITY
            };
            if e2 <= thr2 {
                score += e2;
                count += 1;
            } else {
                score += thr2;
            }
        }
        if best.as_ref().is_none_or(|(s, _, _)| score < *s) {
            best = Some((score, count, pose));
            let w = count as f64 / n as f64;
            let p_all_inliers = w.powi(sample_size as i32);
            if p_all_inliers >= 1.0 - 1e-15 {
                max_iterations = iterations;
            } else if p_all_inliers > 0.0 {
                let k = (1.0 - config.confidence).ln() / (1.0 - p_all_inliers).ln();
                if k.is_finite() && k >= 0.0 {
                    max_iterations = max_iterations.min(k.ceil() as usize);
                }
            }
        }
    }
    let (_, best_count, mut pose) = best.ok_or(PnpError::NoConsensus {
        needed: config.min_inliers,
        best: 0,
    })?;
    if best_count < config.min_inliers {
        return Err(PnpError::NoConsensus {
            needed: config.min_inliers,
            best: best_count,
        });
    }

    let mut inliers = inliers_at(camera, &pose, points_in_obj, pixels, thr);
    pose = refine_pose(
        camera,
        &pose,
        points_in_obj,
        pixels,
        &inliers,
        &RefineOptions::default(),
    );
    inliers = inliers_at(camera, &pose, points_in_obj, pixels, thr);

    if config.robust_refinement {
        // The 20 px threshold admits wrong matches that land near a small object; a Huber
        // loss scaled to the inliers' own spread keeps them from pulling the pose, and the
        // final inlier set is taken at a threshold matched to that spread.
        for _ in 0..3 {
            let mut errors: Vec<f64> = inliers
                .iter()
                .map(|&i| reprojection_error_px(camera, &pose, &points_in_obj[i], &pixels[i]))
                .collect();
            let Some(med) = crate::ransac::median(&mut errors) else {
                break;
            };
            // For 2D Gaussian noise the median error is 1.177 sigma.
            let sigma = (med / 1.177).max(1e-3);
            let tight = (3.0 * sigma).min(thr);
            let core = inliers_at(camera, &pose, points_in_obj, pixels, tight.max(1e-6));
            // Nothing inside the loose threshold lies beyond the tight one: the least
            // squares pose already is the robust one.
            if core.len() < config.min_inliers || core.len() == inliers.len() {
                break;
            }
            pose = refine_pose(
                camera,
                &pose,
                points_in_obj,
                pixels,
                &core,
                &RefineOptions {
                    max_iterations: 30,
                    huber_px: Some(1.345 * sigma),
                },
            );
            inliers = inliers_at(camera, &pose, points_in_obj, pixels, thr);
        }
    }

    if inliers.len() < config.min_inliers {
        return Err(PnpError::NoConsensus {
            needed: config.min_inliers,
            best: inliers.len(),
        });
    }
    let inlier_rmse_px = rmse(camera, &pose, points_in_obj, pixels, &inliers);
    Ok(PnpSolution {
        cam_from_obj: pose,
        inliers,
        inlier_rmse_px,
        iterations,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera() -> PinholeCamera {
        PinholeCamera::new(600.0, 600.0, 320.0, 240.0, 640, 480).unwrap()
    }

    fn scene() -> (Vec<Point3<f64>>, Rigid3) {
        let pts = (0..40)
            .map(|i| {
                let f = f64::from(i);
                Point3::new(
                    (f * 0.37).sin(),
                    (f * 0.73).cos(),
                    ((f * 1.31).sin() + 1.0) * 0.5,
                )
            })
            .collect();
        let pose = rigid(
            Rotation3::from_euler_angles(0.2, -0.4, 0.1),
            Vector3::new(0.1, -0.2, 6.0),
        );
        (pts, pose)
    }

    #[test]
    fn epnp_is_exact_on_noise_free_data() {
        let (pts, pose) = scene();
        let cam = camera();
        let px: Vec<_> = pts
            .iter()
            .map(|p| cam.project(&(pose * p)).unwrap())
            .collect();
        let est = solve_epnp(&pts, &px, &cam).unwrap();
        assert!(crate::frames::rotation_angle_between(&est.rotation, &pose.rotation) < 1e-6);
        assert!((est.translation.vector - pose.translation.vector).norm() < 1e-6);
        // EPnP's three beta approximations are exact from 5 points on.
        for k in 5..10 {
            let e = solve_epnp(&pts[..k], &px[..k], &cam).unwrap();
            assert!((e.translation.vector - pose.translation.vector).norm() < 1e-8);
        }
    }

    #[test]
    fn refinement_recovers_a_perturbed_pose() {
        let (pts, pose) = scene();
        let cam = camera();
        let px: Vec<_> = pts
            .iter()
            .map(|p| cam.project(&(pose * p)).unwrap())
            .collect();
        let start = rigid(
            Rotation3::new(Vector3::new(0.05, -0.03, 0.02)) * pose.rotation,
            pose.translation.vector + Vector3::new(0.2, -0.1, 0.5),
        );
        let idx: Vec<usize> = (0..pts.len()).collect();
        let est = refine_pose(&cam, &start, &pts, &px, &idx, &RefineOptions::default());
        assert!(crate::frames::rotation_angle_between(&est.rotation, &pose.rotation) < 1e-8);
        assert!((est.translation.vector - pose.translation.vector).norm() < 1e-7);
    }

    #[test]
    fn ransac_rejects_gross_outliers() {
        let (pts, pose) = scene();
        let cam = camera();
        let mut px: Vec<_> = pts
            .iter()
            .map(|p| cam.project(&(pose * p)).unwrap())
            .collect();
        for (k, p) in px.iter_mut().enumerate().take(12) {
            *p = Point2::new(30.0 + 13.0 * k as f64, 400.0 - 29.0 * k as f64);
        }
        let sol = solve_pnp_ransac(&pts, &px, &cam, &PnpRansacConfig::default()).unwrap();
        assert!(sol.inliers.len() >= 28);
        assert!((sol.cam_from_obj.translation.vector - pose.translation.vector).norm() < 1e-6);
    }

    #[test]
    fn bad_input_is_refused() {
        let cam = camera();
        let pts = vec![Point3::new(0.0, 0.0, 1.0); 3];
        let px = vec![Point2::new(0.0, 0.0); 3];
        assert!(matches!(
            solve_epnp(&pts, &px, &cam),
            Err(PnpError::TooFewPoints { .. })
        ));
        assert!(matches!(
            solve_epnp(&pts, &px[..2], &cam),
            Err(PnpError::LengthMismatch { .. })
        ));
        let pts = vec![Point3::new(0.0, 0.0, 1.0); 6];
        let px = vec![Point2::new(1.0, 1.0); 6];
        assert!(solve_epnp(&pts, &px, &cam).is_err());
    }
}
