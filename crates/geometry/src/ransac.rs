//! Robust scale fit: RANSAC linear regression `y = s x` without intercept.
//!
//! It follows scikit-learn's `RANSACRegressor(LinearRegression(fit_intercept=False))` with
//! its defaults, which the reference code uses to align relative depth to metric depth:
//! 100 trials, `min_samples = ceil(0.2 n)`, residual threshold = median absolute deviation
//! of `y`, absolute-error loss, the hypothesis with most inliers winning (ties broken by R²
//! on the inliers), a dynamic trial limit for `stop_probability = 0.99`, and a final least
//! squares fit on the winner's inliers.
//!
//! That procedure fits each hypothesis to 20 % of the points, so with many gross outliers
//! every hypothesis is contaminated and the result is biased (a factor of 2 with 40 %
//! outliers far from the line; about 1 % with 40 % mild multiplicative ones).
//! [`ScaleFitMethod::OnePoint`] is the robust alternative: one-point hypotheses
//! (`s = y / x`), scored by relative residual (depth noise grows with depth), then inliers
//! re-selected at three robust standard deviations until stable.

use rand::seq::index::sample;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum ScaleFitError {
    #[error("x and y have different lengths ({x} and {y})")]
    LengthMismatch { x: usize, y: usize },
    #[error("need at least {needed} finite (x, y) pairs, got {got}")]
    TooFewPoints { needed: usize, got: usize },
    #[error("no trial found a valid model (all sampled x were zero)")]
    NoValidModel,
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum ScaleFitMethod {
    /// scikit-learn's procedure with the reference's settings.
    #[default]
    Reference,
    /// One-point hypotheses, MSAC on relative residuals with this threshold (e.g. 0.05 for
    /// 5 %), then iterative re-selection of inliers.
    OnePoint { relative_threshold: f64 },
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScaleRansacConfig {
    pub method: ScaleFitMethod,
    pub max_trials: usize,
    /// `min_samples` as a fraction of the points (rounded up).
    pub min_samples_fraction: f64,
    /// `None`: median absolute deviation of `y`, as scikit-learn.
    pub residual_threshold: Option<f64>,
    pub stop_probability: f64,
    pub seed: u64,
}

impl Default for ScaleRansacConfig {
    fn default() -> Self {
        Self {
            method: ScaleFitMethod::Reference,
            max_trials: 100,
            min_samples_fraction: 0.2,
            residual_threshold: None,
            stop_probability: 0.99,
            seed: 0,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct ScaleFit {
    pub scale: f64,
    pub inlier_mask: Vec<bool>,
    pub inlier_count: usize,
    pub residual_threshold: f64,
    pub trials: usize,
}

/// Least-squares `s` of `y = s x` over the given indices; `None` when all x are zero.
fn fit_through_origin(x: &[f64], y: &[f64], idx: impl Iterator<Item = usize>) -> Option<f64> {
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for i in idx {
        sxy += x[i] * y[i];
        sxx += x[i] * x[i];
    }
    (sxx > 0.0).then(|| sxy / sxx)
}

/// Median of a slice (mean of the two middle values for an even count), as numpy's.
pub fn median(values: &mut [f64]) -> Option<f64> {
    let n = values.len();
    if n == 0 {
        return None;
    }
    let mid = n / 2;
    let (_, upper, _) = values.select_nth_unstable_by(mid, f64::total_cmp);
    let upper = *upper;
    if n % 2 == 1 {
        return Some(upper);
    }
    let lower = values[..mid]
        .iter()
        .copied()
        .fold(f64::NEG_INFINITY, f64::max);
    Some((lower + upper) / 2.0)
}

/// scikit-learn's `_dynamic_max_trials`.
fn dynamic_max_trials(
    n_inliers: usize,
    n_samples: usize,
    min_samples: usize,
    probability: f64,
) -> f64 {
    let inlier_ratio = n_inliers as f64 / n_samples as f64;
    let nom = (1.0 - probability).max(f64::EPSILON);
    let denom = (1.0 - inlier_ratio.powi(min_samples as i32)).max(f64::EPSILON);
    if nom == 1.0 {
        return 0.0;
    }
    if denom == 1.0 {
        return f64::INFINITY;
    }
    (nom.ln() / denom.ln()).ceil().abs()
}

/// How many `(x, y)` pairs are finite; `x` and `y` must be as long as each other.
fn finite_pairs(x: &[f64], y: &[f64]) -> Result<usize, ScaleFitError> {
    if x.len() != y.len() {
        return Err(ScaleFitError::LengthMismatch {
            x: x.len(),
            y: y.len(),
        });
    }
    Ok(x.iter()
        .zip(y)
        .filter(|(a, b)| a.is_finite() && b.is_finite())
        .count())
}

/// R² of `y ≈ s x` over the inliers (scikit-learn's `score`).
fn r2(x: &[f64], y: &[f64], mask: &[bool], s: f64) -> f64 {
    let (mut n, mut sum) = (0usize, 0.0);
    for i in 0..x.len() {
        if mask[i] {
            n += 1;
            sum += y[i];
        }
    }
    if n == 0 {
        return f64::NEG_INFINITY;
    }
    let mean = sum / n as f64;
    let (mut ss_res, mut ss_tot) = (0.0, 0.0);
    for i in 0..x.len() {
        if mask[i] {
            ss_res += (y[i] - s * x[i]).powi(2);
            ss_tot += (y[i] - mean).powi(2);
        }
    }
    if ss_tot > 0.0 {
        1.0 - ss_res / ss_tot
    } else if ss_res == 0.0 {
        1.0
    } else {
        0.0
    }
}

/// Fits `y = s x` robustly. Non-finite pairs must be removed by the caller; they are
/// refused here rather than silently skipped.
pub fn fit_scale_ransac(
    x: &[f64],
    y: &[f64],
    config: &ScaleRansacConfig,
) -> Result<ScaleFit, ScaleFitError> {
    let finite = finite_pairs(x, y)?;
    let n = x.len();
    let min_samples = match config.method {
        ScaleFitMethod::Reference => {
            ((config.min_samples_fraction * n as f64).ceil() as usize).max(1)
        }
        ScaleFitMethod::OnePoint { .. } => 1,
    };
    if finite != n || n < min_samples.max(2) {
        return Err(ScaleFitError::TooFewPoints {
            needed: min_samples.max(2),
            got: finite,
        });
    }
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    match config.method {
        ScaleFitMethod::Reference => sklearn_ransac(x, y, config, min_samples, &mut rng),
        ScaleFitMethod::OnePoint { relative_threshold } => {
            one_point_ransac(x, y, config.max_trials, relative_threshold, &mut rng)
        }
    }
}

fn sklearn_ransac(
    x: &[f64],
    y: &[f64],
    config: &ScaleRansacConfig,
    min_samples: usize,
    rng: &mut ChaCha8Rng,
) -> Result<ScaleFit, ScaleFitError> {
    let n = x.len();
    let threshold = match config.residual_threshold {
        Some(t) => t,
        None => {
            let mut ys = y.to_vec();
            let med = median(&mut ys).ok_or(ScaleFitError::TooFewPoints { needed: 2, got: 0 })?;
            let mut dev: Vec<f64> = y.iter().map(|v| (v - med).abs()).collect();
            median(&mut dev).ok_or(ScaleFitError::TooFewPoints { needed: 2, got: 0 })?
        }
    };
    let mut best: Option<(usize, f64, Vec<bool>)> = None;
    let mut mask = vec![false; n];
    let mut max_trials = config.max_trials as f64;
    let mut trials = 0;
    while (trials as f64) < max_trials {
        trials += 1;
        let subset = sample(rng, n, min_samples);
        let Some(s) = fit_through_origin(x, y, subset.iter()) else {
            continue;
        };
        let mut count = 0;
        for i in 0..n {
            mask[i] = (y[i] - s * x[i]).abs() <= threshold;
            count += usize::from(mask[i]);
        }
        let best_count = best.as_ref().map_or(0, |b| b.0);
        if count == 0 || count < best_count {
            continue;
        }
        let score = r2(x, y, &mask, s);
        if let Some((bc, bs, _)) = &best {
            if count == *bc && score < *bs {
                continue;
            }
        }
        best = Some((count, score, mask.clone()));
        max_trials = max_trials.min(dynamic_max_trials(
            count,
            n,
            min_samples,
            config.stop_probability,
        ));
    }
    let (inlier_count, _, inlier_mask) = best.ok_or(ScaleFitError::NoValidModel)?;
    let scale = fit_through_origin(x, y, (0..n).filter(|&i| inlier_mask[i]))
        .ok_or(ScaleFitError::NoValidModel)?;
    Ok(ScaleFit {
        scale,
        inlier_mask,
        inlier_count,
        residual_threshold: threshold,
        trials,
    })
}

fn one_point_ransac(
    x: &[f64],
    y: &[f64],
    max_trials: usize,
    relative_threshold: f64,
    rng: &mut ChaCha8Rng,
) -> Result<ScaleFit, ScaleFitError> {
    let n = x.len();
    let relative = |s: f64, i: usize| ((y[i] - s * x[i]) / x[i]).abs();
    let t2 = relative_threshold * relative_threshold;
    let mut best: Option<(f64, f64)> = None;
    let mut trials = 0;
    for _ in 0..max_trials {
        trials += 1;
        let i = rng.gen_range(0..n);
        if x[i] == 0.0 {
            continue;
        }
        let s = y[i] / x[i];
        // MSAC on relative residuals of points with x != 0.
        let cost: f64 = (0..n)
            .filter(|&k| x[k] != 0.0)
            .map(|k| {
                (relative(s, k) / s.abs().max(f64::MIN_POSITIVE))
                    .powi(2)
                    .min(t2)
            })
            .sum();
        if best.is_none_or(|(c, _)| cost < c) {
            best = Some((cost, s));
        }
    }
    let (_, mut scale) = best.ok_or(ScaleFitError::NoValidModel)?;
    let mut cut = relative_threshold * scale.abs();
    let mut inlier_mask: Vec<bool> = Vec::new();
    for _ in 0..20 {
        let mask: Vec<bool> = (0..n)
            .map(|i| x[i] != 0.0 && relative(scale, i) <= cut)
            .collect();
        let Some(s) = fit_through_origin(x, y, (0..n).filter(|&i| mask[i])) else {
            return Err(ScaleFitError::NoValidModel);
        };
        let stable = mask == inlier_mask;
        scale = s;
        inlier_mask = mask;
        if stable {
            break;
        }
        let mut r: Vec<f64> = (0..n)
            .filter(|&i| inlier_mask[i])
            .map(|i| relative(scale, i))
            .collect();
        let Some(mad) = median(&mut r) else { break };
        // 1.4826 MAD estimates the standard deviation; keep three of them.
        cut = (3.0 * 1.4826 * mad).max(1e-12 * scale.abs());
    }
    let inlier_count = inlier_mask.iter().filter(|m| **m).count();
    Ok(ScaleFit {
        scale,
        inlier_mask,
        inlier_count,
        residual_threshold: cut,
        trials,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_matches_numpy() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), Some(2.5));
        assert_eq!(median(&mut []), None);
    }

    #[test]
    fn exact_data_gives_exact_scale() {
        let x: Vec<f64> = (1..=50).map(f64::from).collect();
        let y: Vec<f64> = x.iter().map(|v| 2.5 * v).collect();
        let fit = fit_scale_ransac(&x, &y, &ScaleRansacConfig::default()).unwrap();
        assert!((fit.scale - 2.5).abs() < 1e-12);
        assert_eq!(fit.inlier_count, 50);
        // All points are inliers after one trial, so the dynamic limit stops at once.
        assert_eq!(fit.trials, 1);
    }

    #[test]
    fn bad_input_is_refused() {
        assert!(matches!(
            fit_scale_ransac(&[1.0], &[1.0, 2.0], &ScaleRansacConfig::default()),
            Err(ScaleFitError::LengthMismatch { .. })
        ));
        assert!(matches!(
            fit_scale_ransac(&[1.0, f64::NAN], &[1.0, 2.0], &ScaleRansacConfig::default()),
            Err(ScaleFitError::TooFewPoints { .. })
        ));
        assert!(matches!(
            fit_scale_ransac(&[0.0; 10], &[1.0; 10], &ScaleRansacConfig::default()),
            Err(ScaleFitError::NoValidModel)
        ));
    }
}

/// A robust `y = s x + t`.
#[derive(Debug, Clone, PartialEq)]
pub struct AffineFit {
    pub scale: f64,
    pub shift: f64,
    pub inlier_count: usize,
    pub trials: usize,
}

/// Least-squares `(s, t)` of `y = s x + t` over the given indices; `None` when the x are
/// all equal (or fewer than two).
fn fit_line(x: &[f64], y: &[f64], idx: impl Iterator<Item = usize> + Clone) -> Option<(f64, f64)> {
    let (mut n, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for i in idx.clone() {
        n += 1.0;
        sx += x[i];
        sy += y[i];
    }
    if n < 2.0 {
        return None;
    }
    let (mx, my) = (sx / n, sy / n);
    let (mut sxx, mut sxy) = (0.0, 0.0);
    for i in idx {
        sxx += (x[i] - mx) * (x[i] - mx);
        sxy += (x[i] - mx) * (y[i] - my);
    }
    (sxx > 0.0).then(|| {
        let s = sxy / sxx;
        (s, my - s * mx)
    })
}

/// Fits `y = s x + t` robustly, for relative maps that are right up to a scale and a
/// shift (affine-invariant depth, or disparity fitted against 1 / metric depth): two-point
/// hypotheses scored by relative residual `|s x + t - y| / |y|` with MSAC (truncated
/// squared cost), the best one's inliers refitted by least squares and re-selected until
/// stable. Seeded; non-finite pairs are refused.
pub fn fit_affine_ransac(
    x: &[f64],
    y: &[f64],
    max_trials: usize,
    relative_threshold: f64,
    seed: u64,
) -> Result<AffineFit, ScaleFitError> {
    let finite = finite_pairs(x, y)?;
    let n = x.len();
    if finite != n || n < 2 {
        return Err(ScaleFitError::TooFewPoints {
            needed: 2,
            got: finite,
        });
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let cost_of = |s: f64, t: f64| -> f64 {
        let t2 = relative_threshold * relative_threshold;
        (0..n)
            .map(|i| {
                let r = (s * x[i] + t - y[i]) / y[i].abs().max(f64::MIN_POSITIVE);
                (r * r).min(t2)
            })
            .sum()
    };
    let mut best: Option<(f64, f64, f64)> = None;
    let mut trials = 0;
    for _ in 0..max_trials.max(1) {
        trials += 1;
        let a = rng.gen_range(0..n);
        let b = rng.gen_range(0..n);
        if a == b || x[a] == x[b] {
            continue;
        }
        let s = (y[b] - y[a]) / (x[b] - x[a]);
        let t = y[a] - s * x[a];
        let c = cost_of(s, t);
        if best.is_none_or(|(_, _, bc)| c < bc) {
            best = Some((s, t, c));
        }
    }
    let (mut s, mut t, _) = best.ok_or(ScaleFitError::NoValidModel)?;
    let inliers = |s: f64, t: f64| -> Vec<usize> {
        (0..n)
            .filter(|&i| (s * x[i] + t - y[i]).abs() <= relative_threshold * y[i].abs())
            .collect()
    };
    let mut chosen = inliers(s, t);
    for _ in 0..20 {
        let Some((ns, nt)) = fit_line(x, y, chosen.iter().copied()) else {
            break;
        };
        let next = inliers(ns, nt);
        (s, t) = (ns, nt);
        if next == chosen {
            break;
        }
        chosen = next;
    }
    Ok(AffineFit {
        scale: s,
        shift: t,
        inlier_count: chosen.len(),
        trials,
    })
}

#[cfg(test)]
mod affine_tests {
    use super::*;
    use rand_distr::{Distribution, Normal};

    /// Disparity-like data: y = 0.8 x + 0.05 with 1 % noise and 30 % gross outliers; the
    /// fit finds the line within the noise, seeded.
    #[test]
    fn an_affine_fit_ignores_outliers_and_finds_scale_and_shift() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let noise = Normal::new(0.0, 0.01).unwrap_or_else(|_| unreachable!());
        let (mut x, mut y) = (Vec::new(), Vec::new());
        for i in 0..2000 {
            let xi: f64 = rng.gen_range(0.1..2.0);
            let clean = 0.8 * xi + 0.05;
            let yi = if i % 10 < 3 {
                clean * rng.gen_range(1.5..4.0)
            } else {
                clean * (1.0 + noise.sample(&mut rng))
            };
            x.push(xi);
            y.push(yi);
        }
        let fit = fit_affine_ransac(&x, &y, 200, 0.05, 3).unwrap();
        assert!((fit.scale - 0.8).abs() < 0.01, "{fit:?}");
        assert!((fit.shift - 0.05).abs() < 0.01, "{fit:?}");
        assert!(
            fit.inlier_count > 1300 && fit.inlier_count < 1500,
            "{fit:?}"
        );
        assert_eq!(fit, fit_affine_ransac(&x, &y, 200, 0.05, 3).unwrap());
        assert!(fit_affine_ransac(&[1.0], &[1.0], 10, 0.05, 0).is_err());
        assert!(fit_affine_ransac(&[1.0, f64::NAN], &[1.0, 2.0], 10, 0.05, 0).is_err());
    }
}
