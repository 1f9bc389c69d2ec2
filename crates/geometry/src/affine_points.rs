//! Camera-space geometry from an affine-invariant point map (MoGe's network output):
//! the points are right up to a global scale and a shift along z, and the focal length is
//! unknown. MoGe's `infer()` recovers both after the network; this is that recovery, so an
//! exported MoGe (which holds only the network) gives the geometry MoGe itself would.
//!
//! The method (`moge/utils/geometry_torch.py`, `recover_focal_shift`): the point map and a
//! view-plane grid are downsampled to 64 x 64 by nearest neighbour (as `F.interpolate`
//! does), the valid points kept, and `min_shift |f(shift) * xy / (z + shift) - uv|²` solved
//! from a start of 0, with the focal `f` in closed form for each shift (or given). `uv` is
//! the pixel grid normalised by the half diagonal. MoGe's Levenberg-Marquardt (SciPy's
//! MINPACK, `ftol=1e-3`) stops early, and where the optimum is far (random weights, or a
//! nearly orthographic view) the early stop is the answer MoGe gives; so the iteration is
//! MINPACK's own, step for step, not a solve to convergence.

/// The side of the grid the shift is solved on (MoGe's `downsample_size`).
pub const RECOVERY_GRID: usize = 64;

/// What the recovery found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FocalShift {
    /// Focal length relative to half the image diagonal.
    pub focal: f64,
    /// Add to every point's z to reach camera space.
    pub shift: f64,
}

impl FocalShift {
    /// Normalised intrinsics (row 0 by the width, row 1 by the height, principal point at
    /// the centre), MoGe's `intrinsics_from_focal_center(fx, fy, 0.5, 0.5)`.
    pub fn normalised_k(&self, width: usize, height: usize) -> [[f64; 3]; 3] {
        let aspect = width as f64 / height as f64;
        let diagonal = (1.0 + aspect * aspect).sqrt();
        let fx = self.focal / 2.0 * diagonal / aspect;
        let fy = self.focal / 2.0 * diagonal;
        [[fx, 0.0, 0.5], [0.0, fy, 0.5], [0.0, 0.0, 1.0]]
    }
}

/// MoGe's `normalized_view_plane_uv`: `(u, v)` of pixel `(col, row)`, float32 as MoGe
/// computes it (`torch.linspace` over the span shrunk by half a pixel at each end).
pub fn view_plane_uv(col: usize, row: usize, width: usize, height: usize) -> [f32; 2] {
    let aspect = width as f64 / height as f64;
    let span_x = (aspect / (1.0 + aspect * aspect).sqrt()) as f32;
    let span_y = (1.0 / (1.0 + aspect * aspect).sqrt()) as f32;
    [
        linspace(-span_x * (width as f32 - 1.0) / width as f32, col, width),
        linspace(-span_y * (height as f32 - 1.0) / height as f32, row, height),
    ]
}

/// Element `i` of `torch.linspace(start, -start, n)` in float32: torch computes the first
/// half from the start and the second half back from the end.
fn linspace(start: f32, i: usize, n: usize) -> f32 {
    if n <= 1 {
        return start;
    }
    let end = -start;
    let step = (end - start) / (n - 1) as f32;
    let halfway = n / 2;
    if i < halfway {
        start + step * i as f32
    } else {
        end - step * (n - 1 - i) as f32
    }
}

/// The source index `F.interpolate(mode='nearest')` reads for output index `out` when
/// resizing `input` samples to `output` (float32 scale, as PyTorch computes it).
pub fn nearest_source(out: usize, input: usize, output: usize) -> usize {
    if input == output {
        return out;
    }
    let scale = input as f32 / output as f32;
    ((out as f32 * scale).floor() as usize).min(input.saturating_sub(1))
}

/// Recovers MoGe's focal and shift from a `height x width` point map (row-major `[x, y, z]`)
/// and its validity mask (`None`: every point). `known_focal`: solve only the shift.
/// Returns MoGe's fallback (focal 1, shift 0) when fewer than two points are valid, and
/// `None` when the map's size does not match `width x height`.
pub fn recover_focal_shift(
    points: &[[f32; 3]],
    mask: Option<&[bool]>,
    width: usize,
    height: usize,
    known_focal: Option<f64>,
) -> Option<FocalShift> {
    let count = width.checked_mul(height)?;
    if count == 0 || points.len() != count || mask.is_some_and(|m| m.len() != count) {
        return None;
    }
    let mut samples: Vec<([f64; 2], [f64; 2], f64)> = Vec::new();
    for gy in 0..RECOVERY_GRID {
        let row = nearest_source(gy, height, RECOVERY_GRID);
        for gx in 0..RECOVERY_GRID {
            let col = nearest_source(gx, width, RECOVERY_GRID);
            let i = row * width + col;
            if mask.is_some_and(|m| !m[i]) {
                continue;
            }
            let [x, y, z] = points[i];
            let uv = view_plane_uv(col, row, width, height);
            samples.push((
                [f64::from(uv[0]), f64::from(uv[1])],
                [f64::from(x), f64::from(y)],
                f64::from(z),
            ));
        }
    }
    if samples.len() < 2 {
        return Some(FocalShift {
            focal: known_focal.unwrap_or(1.0),
            shift: 0.0,
        });
    }
    let shift = solve_shift(&samples, known_focal);
    let focal = known_focal.unwrap_or_else(|| optimal_focal(&samples, shift));
    Some(FocalShift { focal, shift })
}

/// The focal that best maps the projected points onto the grid for a shift (closed form).
fn optimal_focal(samples: &[([f64; 2], [f64; 2], f64)], shift: f64) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for (uv, xy, z) in samples {
        let p = [xy[0] / (z + shift), xy[1] / (z + shift)];
        num += p[0] * uv[0] + p[1] * uv[1];
        den += p[0] * p[0] + p[1] * p[1];
    }
    num / den
}

/// MoGe's residuals for a shift: `f * xy / (z + shift) - uv`, `f` given or in closed form.
fn residuals(
    samples: &[([f64; 2], [f64; 2], f64)],
    shift: f64,
    known_focal: Option<f64>,
    out: &mut Vec<f64>,
) {
    let focal = known_focal.unwrap_or_else(|| optimal_focal(samples, shift));
    out.clear();
    for (uv, xy, z) in samples {
        let d = z + shift;
        out.push(focal * xy[0] / d - uv[0]);
        out.push(focal * xy[1] / d - uv[1]);
    }
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

/// `scipy.optimize.least_squares(fn, x0=0, ftol=1e-3, method='lm')` for one unknown, as
/// MoGe calls it (SciPy >= 1.16: MINPACK's `lmder` with a forward-difference Jacobian of
/// relative step sqrt(eps), `x_scale='jac'`, xtol = gtol = 1e-8, at most 100 function
/// evaluations). With one unknown MINPACK's QR and `lmpar` reduce to scalars, written
/// out here; the steps, the trust-region updates and every stopping test are MINPACK's,
/// so the iteration stops where MoGe's does, early stop included.
fn solve_shift(samples: &[([f64; 2], [f64; 2], f64)], known_focal: Option<f64>) -> f64 {
    const FTOL: f64 = 1e-3;
    const XTOL: f64 = 1e-8;
    const GTOL: f64 = 1e-8;
    const MAXFEV: usize = 100;
    const FACTOR: f64 = 100.0;
    let epsmch = f64::EPSILON;
    let mut fvec = Vec::new();
    let mut trial = Vec::new();
    let mut ahead = Vec::new();
    let mut x = 0.0f64;
    residuals(samples, x, known_focal, &mut fvec);
    let mut nfev = 1usize;
    let mut fnorm = norm(&fvec);
    let mut par = 0.0f64;
    let mut iter = 1usize;
    let (mut diag, mut delta, mut xnorm) = (1.0f64, 0.0f64, 0.0f64);
    loop {
        // SciPy's '2-point' Jacobian: h = sqrt(eps) * sign(x) * max(1, |x|), made exact.
        let sign = if x >= 0.0 { 1.0 } else { -1.0 };
        let h = f64::EPSILON.sqrt() * sign * x.abs().max(1.0);
        let dx = (x + h) - x;
        residuals(samples, x + dx, known_focal, &mut ahead);
        let jac: Vec<f64> = ahead.iter().zip(&fvec).map(|(a, f)| (a - f) / dx).collect();
        // QR of one column: |R| is its norm, R * (Q^T f) = J^T f.
        let acnorm = norm(&jac);
        let jtf: f64 = jac.iter().zip(&fvec).map(|(j, f)| j * f).sum();
        let r = acnorm;
        let qtf = if r != 0.0 { jtf / r } else { 0.0 };
        if iter == 1 {
            diag = if acnorm == 0.0 { 1.0 } else { acnorm };
            xnorm = (diag * x).abs();
            delta = FACTOR * xnorm;
            if delta == 0.0 {
                delta = FACTOR;
            }
        }
        let gnorm = if fnorm != 0.0 && acnorm != 0.0 {
            (r * (qtf / fnorm) / acnorm).abs()
        } else {
            0.0
        };
        if gnorm <= GTOL {
            return x;
        }
        diag = diag.max(acnorm);
        loop {
            let (step, new_par) = lmpar(r, diag, qtf, delta, par);
            par = new_par;
            let p = -step;
            let pnorm = (diag * p).abs();
            if iter == 1 {
                delta = delta.min(pnorm);
            }
            residuals(samples, x + p, known_focal, &mut trial);
            nfev += 1;
            let fnorm1 = norm(&trial);
            let actred = if 0.1 * fnorm1 < fnorm {
                1.0 - (fnorm1 / fnorm).powi(2)
            } else {
                -1.0
            };
            let temp1 = (r * p).abs() / fnorm;
            let temp2 = par.sqrt() * pnorm / fnorm;
            let prered = temp1 * temp1 + temp2 * temp2 / 0.5;
            let dirder = -(temp1 * temp1 + temp2 * temp2);
            let ratio = if prered != 0.0 { actred / prered } else { 0.0 };
            if ratio <= 0.25 {
                let mut temp = if actred >= 0.0 {
                    0.5
                } else {
                    0.5 * dirder / (dirder + 0.5 * actred)
                };
                if 0.1 * fnorm1 >= fnorm || temp < 0.1 {
                    temp = 0.1;
                }
                delta = temp * delta.min(pnorm / 0.1);
                par /= temp;
            } else if par == 0.0 || ratio >= 0.75 {
                delta = pnorm / 0.5;
                par *= 0.5;
            }
            if ratio >= 1e-4 {
                x += p;
                std::mem::swap(&mut fvec, &mut trial);
                xnorm = (diag * x).abs();
                fnorm = fnorm1;
                iter += 1;
            }
            let small_reduction = actred.abs() <= FTOL && prered <= FTOL && 0.5 * ratio <= 1.0;
            if small_reduction || delta <= XTOL * xnorm || !x.is_finite() {
                return x;
            }
            let tiny = actred.abs() <= epsmch && prered <= epsmch && 0.5 * ratio <= 1.0;
            if nfev >= MAXFEV || tiny || delta <= epsmch * xnorm || gnorm <= epsmch {
                return x;
            }
            if ratio >= 1e-4 {
                break;
            }
        }
    }
}

/// MINPACK's `lmpar` for one unknown: the Levenberg-Marquardt parameter for which the
/// scaled step `|diag * x|` is within 10 % of `delta` (or the Gauss-Newton step when that
/// is shorter), and the step `x` solving `(r^2 + par diag^2) x = r qtb`.
fn lmpar(r: f64, diag: f64, qtb: f64, delta: f64, par_in: f64) -> (f64, f64) {
    let dwarf = f64::MIN_POSITIVE;
    let gauss_newton = if r != 0.0 { qtb / r } else { 0.0 };
    let mut x = gauss_newton;
    let mut dxnorm = (diag * x).abs();
    let mut fp = dxnorm - delta;
    if fp <= 0.1 * delta {
        return (x, 0.0);
    }
    // Bounds on the parameter, from the Newton step on |D x(par)| - delta.
    let mut parl = 0.0;
    if r != 0.0 {
        let temp = diag / r.abs();
        parl = ((fp / delta) / temp) / temp;
    }
    let gnorm = (r * qtb / diag).abs();
    let mut paru = gnorm / delta;
    if paru == 0.0 {
        paru = dwarf / delta.min(0.1);
    }
    let mut par = par_in.max(parl).min(paru);
    if par == 0.0 {
        par = gnorm / dxnorm;
    }
    for iter in 1..=10 {
        if par == 0.0 {
            par = dwarf.max(0.001 * paru);
        }
        let sdiag = (r * r + par * diag * diag).sqrt();
        x = r * qtb / (sdiag * sdiag);
        dxnorm = (diag * x).abs();
        let previous = fp;
        fp = dxnorm - delta;
        if fp.abs() <= 0.1 * delta
            || (parl == 0.0 && fp <= previous && previous < 0.0)
            || iter == 10
        {
            break;
        }
        let temp = diag / sdiag;
        let parc = ((fp / delta) / temp) / temp;
        if fp > 0.0 {
            parl = parl.max(par);
        }
        if fp < 0.0 {
            paru = paru.min(par);
        }
        par = parl.max(par + parc);
    }
    (x, par)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tilted plane seen by a camera of known focal, then shifted along z and scaled:
    /// the recovery finds the shift and the focal it was made with.
    #[test]
    fn a_shifted_and_scaled_point_map_gives_back_its_shift_and_focal() {
        let (w, h) = (96usize, 72usize);
        let (true_focal, true_shift, scale) = (1.3f64, -2.5f64, 0.37f64);
        let mut points = Vec::with_capacity(w * h);
        for row in 0..h {
            for col in 0..w {
                let [u, v] = view_plane_uv(col, row, w, h);
                let z = 4.0 + 0.8 * f64::from(v) + 0.3 * f64::from(u);
                let x = f64::from(u) * z / true_focal;
                let y = f64::from(v) * z / true_focal;
                points.push([
                    (scale * x) as f32,
                    (scale * y) as f32,
                    (scale * (z + true_shift)) as f32,
                ]);
            }
        }
        let found = recover_focal_shift(&points, None, w, h, None).unwrap();
        assert!(
            (found.shift - (-scale * true_shift)).abs() < 1e-4,
            "{found:?}"
        );
        // The focal is scale-free: x / (z + shift) is the same at any scale.
        assert!((found.focal - true_focal).abs() < 1e-6, "{found:?}");
        let only_shift = recover_focal_shift(&points, None, w, h, Some(true_focal)).unwrap();
        assert!(
            (only_shift.shift - (-scale * true_shift)).abs() < 1e-4,
            "{only_shift:?}"
        );
        // A mask that leaves one point: MoGe's fallback.
        let mut mask = vec![false; w * h];
        mask[0] = true;
        let fallback = recover_focal_shift(&points, Some(&mask), w, h, None).unwrap();
        assert_eq!((fallback.focal, fallback.shift), (1.0, 0.0));
        assert!(recover_focal_shift(&points, None, w + 1, h, None).is_none());
    }

    #[test]
    fn the_grid_and_the_sampling_follow_torch() {
        // torch.linspace(-a, a, 5) is symmetric and hits both ends exactly.
        let row: Vec<f32> = (0..5).map(|i| linspace(-0.75, i, 5)).collect();
        assert_eq!(row, [-0.75, -0.375, 0.0, 0.375, 0.75]);
        // F.interpolate(nearest) from 100 to 64: floor(i * 1.5625).
        assert_eq!(nearest_source(63, 100, 64), 98);
        assert_eq!(nearest_source(1, 100, 64), 1);
        assert_eq!(nearest_source(5, 64, 64), 5);
        // Upsampling repeats.
        assert_eq!(nearest_source(63, 32, 64), 31);
        let k = FocalShift {
            focal: 1.0,
            shift: 0.0,
        }
        .normalised_k(4, 3);
        assert!((k[0][0] - 0.625).abs() < 1e-12 && (k[1][1] - 0.8333333333333334).abs() < 1e-12);
    }
}
