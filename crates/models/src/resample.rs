//! Between images and tensors: resizing, normalisation, and resampling a model's dense
//! output back to the image's resolution.

use image::imageops::{resize, FilterType};
use image::RgbImage;
use la3d_geometry::DepthMap;

/// How a model wants its pixels: `(value / 255 * scale_to_unit ... )` is spelled out in
/// [`Normalisation::apply`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Normalisation {
    /// Multiplies the 0-255 value first (1/255 maps to [0, 1]).
    pub scale: f32,
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

impl Normalisation {
    pub fn apply(&self, value: u8, channel: usize) -> f32 {
        (f32::from(value) * self.scale - self.mean[channel]) / self.std[channel]
    }

    pub fn invert(&self, value: f32, channel: usize) -> u8 {
        let v = (value * self.std[channel] + self.mean[channel]) / self.scale;
        v.round().clamp(0.0, 255.0) as u8
    }
}

/// The image as a `[1, 3, H, W]` tensor, resized to `size` (`(W, H)`) first when given.
pub fn image_to_nchw(
    image: &RgbImage,
    size: Option<(u32, u32)>,
    norm: &Normalisation,
) -> (Vec<f32>, u32, u32) {
    let resized;
    let img = match size {
        Some((w, h)) if (w, h) != image.dimensions() => {
            resized = resize(image, w, h, FilterType::Triangle);
            &resized
        }
        _ => image,
    };
    let (w, h) = img.dimensions();
    let plane = w as usize * h as usize;
    let mut out = vec![0.0f32; 3 * plane];
    for (i, p) in img.pixels().enumerate() {
        for c in 0..3 {
            out[c * plane + i] = norm.apply(p.0[c], c);
        }
    }
    (out, w, h)
}

/// A `[1, 3, H, W]` tensor back to an image.
pub fn nchw_to_image(values: &[f32], width: u32, height: u32, norm: &Normalisation) -> RgbImage {
    let plane = width as usize * height as usize;
    RgbImage::from_fn(width, height, |x, y| {
        let i = y as usize * width as usize + x as usize;
        image::Rgb([0, 1, 2].map(|c| norm.invert(values[c * plane + i], c)))
    })
}

/// Resamples a dense map (row-major, `w x h`) to `out_w x out_h`, pixel centres aligned.
/// Bilinear where all four neighbours are valid depths, nearest otherwise, so invalid
/// pixels never bleed into valid ones.
pub fn resample_depth(values: &[f32], w: u32, h: u32, out_w: u32, out_h: u32) -> DepthMap {
    if (w, h) == (out_w, out_h) {
        return DepthMap {
            width: w,
            height: h,
            values_m: values.to_vec(),
        };
    }
    let (sx, sy) = (w as f64 / out_w as f64, h as f64 / out_h as f64);
    let at = |x: usize, y: usize| values[y * w as usize + x];
    let mut out = Vec::with_capacity(out_w as usize * out_h as usize);
    for oy in 0..out_h {
        let fy = ((oy as f64 + 0.5) * sy - 0.5).clamp(0.0, (h - 1) as f64);
        let (y0, ty) = (fy.floor() as usize, fy - fy.floor());
        let y1 = (y0 + 1).min(h as usize - 1);
        for ox in 0..out_w {
            let fx = ((ox as f64 + 0.5) * sx - 0.5).clamp(0.0, (w - 1) as f64);
            let (x0, tx) = (fx.floor() as usize, fx - fx.floor());
            let x1 = (x0 + 1).min(w as usize - 1);
            let q = [at(x0, y0), at(x1, y0), at(x0, y1), at(x1, y1)];
            let v = if q.iter().all(|v| DepthMap::is_valid_value(*v)) {
                let top = q[0] as f64 * (1.0 - tx) + q[1] as f64 * tx;
                let bottom = q[2] as f64 * (1.0 - tx) + q[3] as f64 * tx;
                (top * (1.0 - ty) + bottom * ty) as f32
            } else {
                let nx = if tx < 0.5 { x0 } else { x1 };
                let ny = if ty < 0.5 { y0 } else { y1 };
                at(nx, ny)
            };
            out.push(v);
        }
    }
    DepthMap {
        width: out_w,
        height: out_h,
        values_m: out,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalisation_round_trips_every_value() {
        let n = Normalisation {
            scale: 1.0 / 255.0,
            mean: [0.485, 0.456, 0.406],
            std: [0.229, 0.224, 0.225],
        };
        for v in 0..=255u8 {
            for c in 0..3 {
                assert_eq!(n.invert(n.apply(v, c), c), v);
            }
        }
    }

    #[test]
    fn resampling_a_linear_ramp_stays_linear_and_invalid_pixels_do_not_spread() {
        // z = 1 + x_centre / 4 on a 4 x 2 map, upsampled x2: interior samples lie on the line.
        let values: Vec<f32> = (0..8).map(|i| 1.0 + (i % 4) as f32 / 4.0).collect();
        let d = resample_depth(&values, 4, 2, 8, 4);
        for x in 1..7u32 {
            let src_x = (x as f64 + 0.5) / 2.0 - 0.5;
            let expected = 1.0 + src_x / 4.0;
            assert!(
                (d.values_m[x as usize] as f64 - expected).abs() < 1e-6,
                "x {x}"
            );
        }
        let mut holes = values.clone();
        holes[1] = f32::NAN;
        let d = resample_depth(&holes, 4, 2, 8, 4);
        let nan = d.values_m.iter().filter(|v| v.is_nan()).count();
        // Only the pixels nearest to the hole are invalid: a 2 x 2 block of the 8 x 4 map.
        assert_eq!(nan, 4);
    }
}
