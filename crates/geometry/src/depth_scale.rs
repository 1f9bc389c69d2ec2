//! Metric scale from depth ratios: `s = median(real / rendered)` over a pixel set.

use thiserror::Error;

use crate::camera::DepthMap;
use crate::ransac::median;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum DepthScaleError {
    #[error("depth maps differ in size ({real_w}x{real_h} and {rendered_w}x{rendered_h})")]
    SizeMismatch {
        real_w: u32,
        real_h: u32,
        rendered_w: u32,
        rendered_h: u32,
    },
    #[error("no pixel of the set has valid depth in both maps")]
    NoValidPixels,
}

/// The median ratio over the listed pixel indices (row-major) where both depths are valid;
/// returns the scale and the number of pixels used.
pub fn median_depth_ratio(
    real: &DepthMap,
    rendered: &DepthMap,
    pixels: impl IntoIterator<Item = usize>,
) -> Result<(f64, usize), DepthScaleError> {
    if real.width != rendered.width || real.height != rendered.height {
        return Err(DepthScaleError::SizeMismatch {
            real_w: real.width,
            real_h: real.height,
            rendered_w: rendered.width,
            rendered_h: rendered.height,
        });
    }
    let mut ratios: Vec<f64> = pixels
        .into_iter()
        .filter_map(|i| {
            let (a, b) = (*real.values_m.get(i)?, *rendered.values_m.get(i)?);
            (DepthMap::is_valid_value(a) && DepthMap::is_valid_value(b))
                .then(|| f64::from(a) / f64::from(b))
        })
        .collect();
    let used = ratios.len();
    let s = median(&mut ratios).ok_or(DepthScaleError::NoValidPixels)?;
    Ok((s, used))
}

/// [`median_depth_ratio`] over the pixels where both masks are set.
pub fn median_depth_ratio_masked(
    real: &DepthMap,
    rendered: &DepthMap,
    mask_a: &[bool],
    mask_b: &[bool],
) -> Result<(f64, usize), DepthScaleError> {
    let idx = mask_a
        .iter()
        .zip(mask_b)
        .enumerate()
        .filter_map(|(i, (a, b))| (*a && *b).then_some(i));
    median_depth_ratio(real, rendered, idx)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ignores_invalid_pixels_and_takes_the_median() {
        let real = DepthMap::new(3, 1, vec![2.0, 6.0, f32::NAN]).unwrap();
        let rendered = DepthMap::new(3, 1, vec![1.0, 2.0, 1.0]).unwrap();
        assert_eq!(median_depth_ratio(&real, &rendered, 0..3), Ok((2.5, 2)));
        assert_eq!(median_depth_ratio(&real, &rendered, [0]), Ok((2.0, 1)));
        assert_eq!(
            median_depth_ratio(&real, &rendered, [2]),
            Err(DepthScaleError::NoValidPixels)
        );
        let masked = median_depth_ratio_masked(&real, &rendered, &[true, false, true], &[true; 3]);
        assert_eq!(masked, Ok((2.0, 1)));
    }

    #[test]
    fn size_mismatch_is_an_error() {
        let a = DepthMap::new(2, 1, vec![1.0; 2]).unwrap();
        let b = DepthMap::new(1, 2, vec![1.0; 2]).unwrap();
        assert!(matches!(
            median_depth_ratio(&a, &b, 0..2),
            Err(DepthScaleError::SizeMismatch { .. })
        ));
    }
}
