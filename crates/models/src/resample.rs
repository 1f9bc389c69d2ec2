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

/// Pillow's `Image.resize(size, Image.BILINEAR)` on an 8-bit RGB image, bit for bit: the
/// triangle filter widened by the scale when shrinking, coefficients in 22-bit fixed point,
/// the horizontal pass first and rounded to 8 bits before the vertical one (Pillow's
/// `Resample.c`). SAM's predictor resizes this way (torchvision's `resize` on a PIL image);
/// the `image` crate's triangle filter works in float, vertical pass first, and differs
/// by a unit here and there, which moves a mask's edge.
pub fn resize_pil_bilinear(image: &RgbImage, width: u32, height: u32) -> RgbImage {
    resize_pil(image, width, height, PilFilter::Bilinear)
}

/// Pillow's resampling filters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PilFilter {
    Bilinear,
    /// Keys' cubic with a = -0.5 (torchvision's native 8-bit antialiased bicubic, which
    /// transformers' image processors use on the CPU, follows Pillow's).
    Bicubic,
}

impl PilFilter {
    fn support(self) -> f64 {
        match self {
            PilFilter::Bilinear => 1.0,
            PilFilter::Bicubic => 2.0,
        }
    }

    fn weight(self, x: f64) -> f64 {
        let x = x.abs();
        match self {
            PilFilter::Bilinear => (1.0 - x).max(0.0),
            PilFilter::Bicubic => {
                const A: f64 = -0.5;
                if x < 1.0 {
                    ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
                } else if x < 2.0 {
                    (((x - 5.0) * x + 8.0) * x - 4.0) * A
                } else {
                    0.0
                }
            }
        }
    }
}

/// Pillow's `Image.resize` on an 8-bit RGB image with `filter`, bit for bit.
pub fn resize_pil(image: &RgbImage, width: u32, height: u32, filter: PilFilter) -> RgbImage {
    resize_fixed_point(image, width, height, filter, Precision::Pillow)
}

/// torchvision's `resize(antialias=True)` of an 8-bit image on the CPU (PyTorch's native
/// 8-bit kernel, which transformers' image processors reach): Pillow's weights, but in
/// 16-bit fixed point with as many fraction bits as the largest weight allows, so it
/// differs from Pillow by up to 2 units on a few pixels.
pub fn resize_torch_u8(image: &RgbImage, width: u32, height: u32, filter: PilFilter) -> RgbImage {
    resize_fixed_point(image, width, height, filter, Precision::Torch)
}

/// How the filters' weights are made integers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Precision {
    /// `PRECISION_BITS` (22) fraction bits in an `int32` (Pillow's `normalize_coeffs_8bpc`).
    Pillow,
    /// An `int16` with the most fraction bits, below 22, that the axis's largest weight
    /// fits (PyTorch's `_compute_index_ranges_int16_weights`).
    Torch,
}

fn resize_fixed_point(
    image: &RgbImage,
    width: u32,
    height: u32,
    filter: PilFilter,
    precision: Precision,
) -> RgbImage {
    let (iw, ih) = image.dimensions();
    if (iw, ih) == (width, height) || width == 0 || height == 0 || iw == 0 || ih == 0 {
        return image::imageops::resize(image, width, height, FilterType::Triangle);
    }
    let (horizontal, hbits) = fixed_coefficients(iw as usize, width as usize, filter, precision);
    let (vertical, vbits) = fixed_coefficients(ih as usize, height as usize, filter, precision);
    let (iw, ow, oh) = (iw as usize, width as usize, height as usize);
    let clip = |acc: i32, bits: u32| (acc >> bits).clamp(0, 255) as u8;
    let src = image.as_raw();
    // Horizontal pass first (both libraries), rounded to 8 bits.
    let mut rows = vec![0u8; ow * ih as usize * 3];
    for y in 0..ih as usize {
        for (x, (start, weights)) in horizontal.iter().enumerate() {
            for c in 0..3 {
                let mut acc: i32 = 1 << (hbits - 1);
                for (k, w) in weights.iter().enumerate() {
                    acc += i32::from(src[(y * iw + start + k) * 3 + c]) * w;
                }
                rows[(y * ow + x) * 3 + c] = clip(acc, hbits);
            }
        }
    }
    let mut out = vec![0u8; ow * oh * 3];
    for (y, (start, weights)) in vertical.iter().enumerate() {
        for x in 0..ow {
            for c in 0..3 {
                let mut acc: i32 = 1 << (vbits - 1);
                for (k, w) in weights.iter().enumerate() {
                    acc += i32::from(rows[((start + k) * ow + x) * 3 + c]) * w;
                }
                out[(y * ow + x) * 3 + c] = clip(acc, vbits);
            }
        }
    }
    RgbImage::from_raw(width, height, out).unwrap_or_else(|| RgbImage::new(width, height))
}

/// Pillow's `PRECISION_BITS` for 8-bit images: 32 - 8 - 2.
const PIL_PRECISION: u32 = 22;

/// Pillow's `precompute_coeffs` (PyTorch's `_compute_weights_aa` computes the same): for
/// each output pixel its first input pixel and normalised weights, made integers by
/// `precision`; and the number of fraction bits.
fn fixed_coefficients(
    input: usize,
    output: usize,
    filter: PilFilter,
    precision: Precision,
) -> (Vec<(usize, Vec<i32>)>, u32) {
    let scale = input as f64 / output as f64;
    let filter_scale = scale.max(1.0);
    let support = filter.support() * filter_scale;
    let float: Vec<(usize, Vec<f64>)> = (0..output)
        .map(|xx| {
            let center = (xx as f64 + 0.5) * scale;
            // C's `(int)` truncates toward zero.
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(input as i64) as usize;
            let weights: Vec<f64> = (xmin..xmax.max(xmin))
                .map(|x| filter.weight((x as f64 - center + 0.5) / filter_scale))
                .collect();
            let total: f64 = weights.iter().sum();
            let weights = if total == 0.0 {
                weights
            } else {
                weights.iter().map(|w| w / total).collect()
            };
            (xmin, weights)
        })
        .collect();
    let bits = match precision {
        Precision::Pillow => PIL_PRECISION,
        Precision::Torch => {
            let max = float
                .iter()
                .flat_map(|(_, w)| w.iter().copied())
                .fold(0.0f64, f64::max);
            (0..22)
                .find(|b| (0.5 + max * f64::from(1u32 << (b + 1))) as i64 >= 1 << 15)
                .unwrap_or(22)
        }
    };
    let fixed = float
        .into_iter()
        .map(|(start, weights)| {
            let ints = weights
                .iter()
                .map(|w| {
                    let v = w * f64::from(1u32 << bits);
                    let v = if v < 0.0 { v - 0.5 } else { v + 0.5 };
                    match precision {
                        Precision::Pillow => v as i32,
                        Precision::Torch => i32::from(v as i16),
                    }
                })
                .collect();
            (start, ints)
        })
        .collect();
    (fixed, bits)
}

/// The image as a `[1, 3, H, W]` tensor resized in float, as Python pipelines do it:
/// normalised at full resolution, then each plane resized by OpenCV's `INTER_CUBIC`
/// (`cv2.resize` on a float image; normalising first is the same, the weights summing to 1).
pub fn image_to_nchw_cubic(
    image: &RgbImage,
    size: (u32, u32),
    norm: &Normalisation,
) -> (Vec<f32>, u32, u32) {
    let (iw, ih) = (image.width() as usize, image.height() as usize);
    let (ow, oh) = (size.0 as usize, size.1 as usize);
    let mut out = Vec::with_capacity(3 * ow * oh);
    for c in 0..3 {
        let plane: Vec<f64> = image
            .pixels()
            .map(|p| f64::from(norm.apply(p.0[c], c)))
            .collect();
        out.extend(
            resize_cubic(&plane, iw, ih, ow, oh)
                .into_iter()
                .map(|v| v as f32),
        );
    }
    (out, size.0, size.1)
}

/// The image as a `[1, 3, H, W]` tensor normalised, then each plane resized as PyTorch's
/// `interpolate(mode="bilinear", align_corners=False, antialias=False)` does (Depth Pro's
/// processor; normalising first is the same, the weights summing to 1).
pub fn image_to_nchw_bilinear(
    image: &RgbImage,
    size: (u32, u32),
    norm: &Normalisation,
) -> (Vec<f32>, u32, u32) {
    let mut out = Vec::with_capacity(3 * size.0 as usize * size.1 as usize);
    for c in 0..3 {
        let plane: Vec<f32> = image.pixels().map(|p| norm.apply(p.0[c], c)).collect();
        out.extend(resample_map(&plane, image.dimensions(), size, false, |_| true).values_m);
    }
    (out, size.0, size.1)
}

/// OpenCV's cubic weights (`interpolateCubic`, A = -0.75), in float32 as OpenCV computes them.
fn cubic_weights(x: f32) -> [f64; 4] {
    const A: f32 = -0.75;
    let c0 = ((A * (x + 1.0) - 5.0 * A) * (x + 1.0) + 8.0 * A) * (x + 1.0) - 4.0 * A;
    let c1 = ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let c2 = ((A + 2.0) * (1.0 - x) - (A + 3.0)) * (1.0 - x) * (1.0 - x) + 1.0;
    let c3 = 1.0 - c0 - c1 - c2;
    [c0, c1, c2, c3].map(f64::from)
}

/// Source taps and weights of each output index along one axis (`cv2.resize` with
/// `INTER_CUBIC`: centres aligned, `fx = (dx + 0.5) * scale - 0.5` in float32, the edge
/// replicated).
fn cubic_taps(input: usize, output: usize) -> Vec<([usize; 4], [f64; 4])> {
    let scale = input as f64 / output as f64;
    let last = input.saturating_sub(1) as i64;
    (0..output)
        .map(|d| {
            let f = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let s = f.floor();
            let taps = [-1i64, 0, 1, 2].map(|k| (s as i64 + k).clamp(0, last) as usize);
            (taps, cubic_weights(f - s))
        })
        .collect()
}

/// A `w x h` plane resized to `ow x oh` by OpenCV's cubic filter (rows, then columns).
pub fn resize_cubic(plane: &[f64], w: usize, h: usize, ow: usize, oh: usize) -> Vec<f64> {
    if (w, h) == (ow, oh) {
        return plane.to_vec();
    }
    let (xs, ys) = (cubic_taps(w, ow), cubic_taps(h, oh));
    let rows: Vec<Vec<f64>> = (0..h)
        .map(|y| {
            let row = &plane[y * w..(y + 1) * w];
            xs.iter()
                .map(|(t, k)| (0..4).map(|j| row[t[j]] * k[j]).sum())
                .collect()
        })
        .collect();
    let mut out = Vec::with_capacity(ow * oh);
    for (t, k) in &ys {
        let taps = [&rows[t[0]], &rows[t[1]], &rows[t[2]], &rows[t[3]]];
        out.extend((0..ow).map(|x| (0..4).map(|j| taps[j][x] * k[j]).sum::<f64>()));
    }
    out
}

/// transformers' `DPTImageProcessor` input size for a `w x h` image with
/// `keep_aspect_ratio=True` (`get_resize_output_image_size`): the aspect kept by the side
/// whose scale is nearer 1 ("scale as little as possible"), each side rounded to the
/// nearest multiple of `multiple` (Python's `round`: half to even).
pub fn keep_aspect_nearest(w: u32, h: u32, target: (u32, u32), multiple: u32) -> (u32, u32) {
    let (sw, sh) = (
        f64::from(target.0) / f64::from(w),
        f64::from(target.1) / f64::from(h),
    );
    let scale = if (1.0 - sw).abs() < (1.0 - sh).abs() {
        sw
    } else {
        sh
    };
    let m = f64::from(multiple.max(1));
    let constrain = |x: f64| ((x / m).round_ties_even() * m).max(0.0) as u32;
    (
        constrain(scale * f64::from(w)),
        constrain(scale * f64::from(h)),
    )
}

/// Depth Anything's input size for a `w x h` image (its `Resize` with
/// `keep_aspect_ratio=True, resize_method='lower_bound'`): the aspect kept, both sides at
/// least the target's, each a multiple of `multiple` (rounded half to even, as NumPy).
pub fn keep_aspect_lower_bound(w: u32, h: u32, target: (u32, u32), multiple: u32) -> (u32, u32) {
    let (tw, th) = (f64::from(target.0), f64::from(target.1));
    let scale = (tw / f64::from(w)).max(th / f64::from(h));
    let m = f64::from(multiple.max(1));
    let constrain = |x: f64, min: f64| {
        let y = (x / m).round_ties_even() * m;
        if y < min {
            (x / m).ceil() * m
        } else {
            y
        }
    };
    (
        constrain(scale * f64::from(w), tw) as u32,
        constrain(scale * f64::from(h), th) as u32,
    )
}

/// A `[1, 3, H, W]` tensor back to an image.
pub fn nchw_to_image(values: &[f32], width: u32, height: u32, norm: &Normalisation) -> RgbImage {
    let plane = width as usize * height as usize;
    RgbImage::from_fn(width, height, |x, y| {
        let i = y as usize * width as usize + x as usize;
        image::Rgb([0, 1, 2].map(|c| norm.invert(values[c * plane + i], c)))
    })
}

/// Resamples a dense map (row-major, `w x h`) to `out_w x out_h`: bilinear where all four
/// neighbours are `valid`, nearest otherwise, so invalid pixels never bleed into valid
/// ones. Pixel centres are aligned (`align_corners=False`), or with `align_corners` the
/// corner pixels (PyTorch's `align_corners=True`).
///
/// The arithmetic is PyTorch's `interpolate(mode="bilinear")` on float32, step for step
/// (`area_pixel_compute_source_index`, the index and weight guards, the width pass inside
/// the height pass): the models' own post-processing resizes so, and float64 here differed
/// by up to 5e-3 relative where a tiny inverse depth (far depth) sits beside a steep edge
/// (`tests/torch_resize.rs`).
pub fn resample_map(
    values: &[f32],
    (w, h): (u32, u32),
    (out_w, out_h): (u32, u32),
    align_corners: bool,
    valid: fn(f32) -> bool,
) -> DepthMap {
    if (w, h) == (out_w, out_h) || w == 0 || h == 0 {
        return DepthMap {
            width: w,
            height: h,
            values_m: values.to_vec(),
        };
    }
    let xs = torch_linear_taps(w as usize, out_w as usize, align_corners);
    let ys = torch_linear_taps(h as usize, out_h as usize, align_corners);
    let at = |x: usize, y: usize| values.get(y * w as usize + x).copied().unwrap_or(f32::NAN);
    let mut out = Vec::with_capacity(out_w as usize * out_h as usize);
    for &(y0, y1, ly0, ly1) in &ys {
        for &(x0, x1, lx0, lx1) in &xs {
            let q = [at(x0, y0), at(x1, y0), at(x0, y1), at(x1, y1)];
            let v = if q.iter().all(|v| valid(*v)) {
                // Fused as PyTorch's vectorised CPU kernels are compiled (bit for bit here;
                // a build without FMA differs by an ulp).
                let top = q[0].mul_add(lx0, q[1] * lx1);
                let bottom = q[2].mul_add(lx0, q[3] * lx1);
                top.mul_add(ly0, bottom * ly1)
            } else {
                let nx = if lx1 < 0.5 { x0 } else { x1 };
                let ny = if ly1 < 0.5 { y0 } else { y1 };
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

/// A dense map resized as PyTorch's `interpolate(mode="bicubic", align_corners=False)`
/// (transformers' `post_process_depth_estimation` for DPT and Depth Anything): Keys' cubic
/// with A = -0.75 on the four taps around each source point, edges replicated, in float32.
/// Where a tap is not `valid`, the nearest tap's value is taken, so invalid pixels never
/// bleed into valid ones.
pub fn resample_map_bicubic(
    values: &[f32],
    (w, h): (u32, u32),
    (out_w, out_h): (u32, u32),
    valid: fn(f32) -> bool,
) -> DepthMap {
    if (w, h) == (out_w, out_h) || w == 0 || h == 0 {
        return DepthMap {
            width: w,
            height: h,
            values_m: values.to_vec(),
        };
    }
    let xs = torch_cubic_taps(w as usize, out_w as usize);
    let ys = torch_cubic_taps(h as usize, out_h as usize);
    let at = |x: usize, y: usize| values.get(y * w as usize + x).copied().unwrap_or(f32::NAN);
    let mut out = Vec::with_capacity(out_w as usize * out_h as usize);
    for (ty, wy, ny) in &ys {
        for (tx, wx, nx) in &xs {
            let mut all_valid = true;
            // PyTorch's loop order, a product then fused multiply-adds; its own kernel still
            // differs by a few float32 ulps (1.4e-6 of the range at worst, `tests/torch_resize.rs`).
            let mut sum = 0.0f32;
            for j in 0..4 {
                let mut row = 0.0f32;
                for i in 0..4 {
                    let v = at(tx[i], ty[j]);
                    all_valid &= valid(v);
                    row = if i == 0 {
                        v * wx[i]
                    } else {
                        v.mul_add(wx[i], row)
                    };
                }
                sum = if j == 0 {
                    row * wy[j]
                } else {
                    row.mul_add(wy[j], sum)
                };
            }
            out.push(if all_valid { sum } else { at(*nx, *ny) });
        }
    }
    DepthMap {
        width: out_w,
        height: out_h,
        values_m: out,
    }
}

/// PyTorch's bicubic taps along one axis: the four clamped indices, their weights
/// (`get_cubic_upsample_coefficients`, float32) and the nearest index.
fn torch_cubic_taps(input: usize, output: usize) -> Vec<([usize; 4], [f32; 4], usize)> {
    const A: f32 = -0.75;
    let near = |x: f32| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let far = |x: f32| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    let scale = input as f32 / output as f32;
    let last = input as i64 - 1;
    (0..output)
        .map(|o| {
            let real = scale * (o as f32 + 0.5) - 0.5;
            let floor = real.floor();
            let t = real - floor;
            let base = floor as i64;
            let taps = [-1i64, 0, 1, 2].map(|k| (base + k).clamp(0, last) as usize);
            let x2 = 1.0 - t;
            let weights = [far(t + 1.0), near(t), near(x2), far(x2 + 1.0)];
            let nearest = (real.round() as i64).clamp(0, last) as usize;
            (taps, weights, nearest)
        })
        .collect()
}

/// For each output index: the two input indices and their weights, in float32 as PyTorch's
/// `compute_indices_weights_linear` makes them.
fn torch_linear_taps(
    input: usize,
    output: usize,
    align_corners: bool,
) -> Vec<(usize, usize, f32, f32)> {
    let scale: f32 = if align_corners {
        if output > 1 {
            (input - 1) as f32 / (output - 1) as f32
        } else {
            0.0
        }
    } else {
        input as f32 / output as f32
    };
    (0..output)
        .map(|o| {
            let real = if align_corners {
                scale * o as f32
            } else {
                (scale * (o as f32 + 0.5) - 0.5).max(0.0)
            };
            let index = (real.floor() as usize).min(input - 1);
            let lambda = (real - index as f32).clamp(0.0, 1.0);
            let next = if index + 1 < input { index + 1 } else { index };
            (index, next, 1.0 - lambda, lambda)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Depth Anything's own sizes for these images (its `image2tensor`, recorded by
    /// `scripts/fixtures/real_models.py`).
    #[test]
    fn the_keep_aspect_rule_gives_depth_anythings_input_sizes() {
        for (w, h, want) in [
            (140, 105, (686, 518)),
            (96, 128, (518, 686)),
            (154, 98, (812, 518)),
            (640, 480, (686, 518)),
            (480, 640, (518, 686)),
            (1000, 750, (686, 518)),
            (333, 517, (518, 798)),
            (112, 112, (518, 518)),
        ] {
            assert_eq!(
                keep_aspect_lower_bound(w, h, (518, 518), 14),
                want,
                "{w} x {h}"
            );
        }
    }

    /// transformers' `DPTImageProcessor` sizes for these images (keep_aspect_ratio,
    /// ensure_multiple_of 14, 518; recorded by `scripts/fixtures/real_models.py`).
    #[test]
    fn the_nearest_keep_aspect_rule_gives_transformers_input_sizes() {
        for (w, h, want) in [
            (140, 105, (518, 392)),
            (96, 128, (392, 518)),
            (154, 98, (518, 336)),
            (640, 480, (686, 518)),
            (480, 640, (518, 686)),
            (1000, 750, (686, 518)),
            (333, 517, (336, 518)),
            (518, 350, (518, 350)),
        ] {
            assert_eq!(keep_aspect_nearest(w, h, (518, 518), 14), want, "{w} x {h}");
        }
    }

    /// OpenCV's cubic filter: the values `cv2.resize(a, size, interpolation=INTER_CUBIC)`
    /// gives for a float64 array (opencv-python-headless 4.x), up and down.
    #[test]
    fn the_cubic_filter_gives_opencvs_values() {
        let a = [0.1, 0.9, 0.3, 0.7, 0.5, 0.2, 0.8, 0.4, 0.6, 0.0, 1.0, 0.25];
        let up = resize_cubic(&a, 4, 3, 7, 5);
        let want_up = [
            -0.028250317102746433,
            0.41416049918595166,
            0.9484219209004423,
            0.6498000402003526,
            0.2462439545847644,
            0.5223502044076441,
            0.7761065277230955,
            0.208829468881169,
            0.39256191226601767,
            0.6277496776531457,
            0.5874499986879527,
            0.47862988475556933,
            0.5452461937855293,
            0.6057900393242676,
            0.5297648489475251,
            0.36087819933891296,
            0.18944969177246093,
            0.509375,
            0.8048287630081177,
            0.5731961250305175,
            0.36031341552734375,
            0.6458390287968061,
            0.34096270151128716,
            0.016387057059080935,
            0.5030187173746526,
            0.9629764167612751,
            0.5727783111350877,
            0.21994622785965703,
            0.6719871177013559,
            0.33148107865697934,
            -0.031188205184602677,
            0.514512499794364,
            1.0223312435114345,
            0.5664659932446184,
            0.15785398912180426,
        ];
        let down = resize_cubic(&a, 4, 3, 3, 2);
        let want_down = [
            0.27361113610677423,
            0.608306884765625,
            0.5982033040374517,
            0.4929795792791993,
            0.50849609375,
            0.390252460539341,
        ];
        for (got, want) in [(up, &want_up[..]), (down, &want_down[..])] {
            assert_eq!(got.len(), want.len());
            for (i, (g, w)) in got.iter().zip(want).enumerate() {
                assert!((g - w).abs() < 1e-6, "{i}: {g} against OpenCV's {w}");
            }
        }
        assert!(resize_cubic(&[0.25; 12], 4, 3, 9, 7)
            .iter()
            .all(|v| (v - 0.25).abs() < 1e-6));
    }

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
        let d = resample_map(&values, (4, 2), (8, 4), false, DepthMap::is_valid_value);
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
        let d = resample_map(&holes, (4, 2), (8, 4), false, DepthMap::is_valid_value);
        let nan = d.values_m.iter().filter(|v| v.is_nan()).count();
        // Only the pixels nearest to the hole are invalid: a 2 x 2 block of the 8 x 4 map.
        assert_eq!(nan, 4);
    }
}
