//! The object crop the image-to-3D stages see (the reference's step 4): a square around
//! the mask in which the object's longer side fills 70 %, super-resolved, resized to
//! 512 x 512 (Lanczos), with the mask as alpha; and the map from crop pixels back to
//! original pixels.

use la3d_formats::mask::Mask;
use la3d_models::{ModelError, RgbImage, RgbaImage, SuperResolutionModel};

use image::imageops::{resize, FilterType};

/// A crop and where it sits in the original image.
#[derive(Debug, Clone)]
pub struct ObjectCrop {
    pub image: RgbaImage,
    /// Original-image coordinate of the crop's top-left corner (pixel edge), pixels.
    pub origin_px: [f64; 2],
    /// Original pixels per crop pixel.
    pub original_px_per_crop_px: f64,
}

impl ObjectCrop {
    /// The original-image pixel (centre convention: integers are pixel centres) of a crop
    /// pixel.
    pub fn to_original(&self, crop_px: [f64; 2]) -> [f64; 2] {
        // `origin_px` is already in centre-convention coordinates (the corner of original
        // pixel `left` is at `left - 0.5`); a crop pixel's centre lies half a crop pixel in.
        [
            self.origin_px[0] + (crop_px[0] + 0.5) * self.original_px_per_crop_px,
            self.origin_px[1] + (crop_px[1] + 0.5) * self.original_px_per_crop_px,
        ]
    }
}

/// Crops `image` around `mask` (same size). Super-resolution runs on the square region
/// only, and only when the region is smaller than the crop (a larger one is downsampled
/// anyway, so upscaling it would add nothing). `None` when the mask is empty.
pub fn object_crop(
    image: &RgbImage,
    mask: &Mask,
    sr: &dyn SuperResolutionModel,
    side_px: u32,
    fill: f64,
) -> Result<Option<ObjectCrop>, ModelError> {
    let Some(b) = mask.bounds() else {
        return Ok(None);
    };
    let (x0, y0, x1, y1) = (
        i64::from(b.min_col),
        i64::from(b.min_row),
        i64::from(b.max_col),
        i64::from(b.max_row),
    );
    let extent = (x1 - x0 + 1).max(y1 - y0 + 1) as f64;
    let side = (extent / fill).ceil().max(1.0) as i64;
    let cx = (x0 + x1) as f64 / 2.0;
    let cy = (y0 + y1) as f64 / 2.0;
    let left = (cx - side as f64 / 2.0 + 0.5).round() as i64;
    let top = (cy - side as f64 / 2.0 + 0.5).round() as i64;
    let (w, h) = (i64::from(image.width()), i64::from(image.height()));
    // Outside the image the region is black and not the object.
    let region = RgbImage::from_fn(side as u32, side as u32, |x, y| {
        let (ox, oy) = (left + i64::from(x), top + i64::from(y));
        if ox >= 0 && oy >= 0 && ox < w && oy < h {
            *image.get_pixel(ox as u32, oy as u32)
        } else {
            image::Rgb([0, 0, 0])
        }
    });
    let detailed = if (side as u32) < side_px {
        sr.upscale(&region)?
    } else {
        region
    };
    let rgb = resize(&detailed, side_px, side_px, FilterType::Lanczos3);
    let scale = side as f64 / f64::from(side_px);
    let mut crop = ObjectCrop {
        image: RgbaImage::default(),
        origin_px: [left as f64 - 0.5, top as f64 - 0.5],
        original_px_per_crop_px: scale,
    };
    crop.image = RgbaImage::from_fn(side_px, side_px, |u, v| {
        let [ox, oy] = crop.to_original([f64::from(u), f64::from(v)]);
        let (ox, oy) = (ox.round() as i64, oy.round() as i64);
        let inside = ox >= 0
            && oy >= 0
            && ox < i64::from(mask.width)
            && oy < i64::from(mask.height)
            && mask.bits[oy as usize * mask.width as usize + ox as usize];
        let p = rgb.get_pixel(u, v).0;
        image::Rgba([p[0], p[1], p[2], if inside { 255 } else { 0 }])
    });
    Ok(Some(crop))
}

/// Amodal completion's answer with the observed object's pixels put back: the model may
/// change only what the mask does not show (the reference does the same).
pub fn paste_visible(observed: &RgbaImage, completed: &RgbaImage) -> RgbaImage {
    RgbaImage::from_fn(observed.width(), observed.height(), |x, y| {
        let o = observed.get_pixel(x, y);
        if o.0[3] == 255 {
            *o
        } else {
            *completed.get_pixel(x, y)
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use la3d_models::builtin::LanczosUpscale;

    fn rect_mask(w: u32, h: u32, x0: u32, y0: u32, x1: u32, y1: u32) -> Mask {
        let bits = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                x >= x0 && x <= x1 && y >= y0 && y <= y1
            })
            .collect();
        Mask {
            width: w,
            height: h,
            bits,
        }
    }

    #[test]
    fn the_objects_longer_side_fills_seventy_percent_and_crop_pixels_map_back() {
        // A 40 x 20 px object at (30..=69, 50..=69) in a 200 x 150 image.
        let img = RgbImage::from_fn(200, 150, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let mask = rect_mask(200, 150, 30, 50, 69, 69);
        let crop = object_crop(&img, &mask, &LanczosUpscale::default(), 512, 0.7)
            .unwrap()
            .unwrap();
        assert_eq!(crop.image.dimensions(), (512, 512));
        let opaque: Vec<(u32, u32)> = crop
            .image
            .enumerate_pixels()
            .filter(|(_, _, p)| p.0[3] == 255)
            .map(|(x, y, _)| (x, y))
            .collect();
        let width = opaque.iter().map(|p| p.0).max().unwrap()
            - opaque.iter().map(|p| p.0).min().unwrap()
            + 1;
        let fill = f64::from(width) / 512.0;
        assert!((fill - 0.7).abs() < 0.02, "fill {fill}");
        // The crop's centre maps to the object's centre, and its colour is the image's there.
        let [ox, oy] = crop.to_original([255.5, 255.5]);
        assert!(
            (ox - 49.5).abs() < 1.0 && (oy - 59.5).abs() < 1.0,
            "{ox} {oy}"
        );
        let p = crop.image.get_pixel(256, 256).0;
        assert!(
            (i32::from(p[0]) - ox.round() as i32).abs() <= 2,
            "{p:?} at {ox}"
        );
        assert!(object_crop(
            &img,
            &rect_mask(200, 150, 1, 1, 0, 0),
            &LanczosUpscale::default(),
            512,
            0.7
        )
        .unwrap()
        .is_none());
    }

    #[test]
    fn crop_pixel_centres_map_to_the_original_pixels_they_cover() {
        // The crop's corner is the corner of original pixel (10, 20).
        let at = |s: f64| ObjectCrop {
            image: RgbaImage::default(),
            origin_px: [9.5, 19.5],
            original_px_per_crop_px: s,
        };
        // One original pixel per crop pixel: crop pixel 0 is original pixel 10, exactly.
        assert_eq!(at(1.0).to_original([0.0, 0.0]), [10.0, 20.0]);
        assert_eq!(at(1.0).to_original([3.0, 1.0]), [13.0, 21.0]);
        // Two per crop pixel: crop pixel 0 covers original pixels 10 and 11, centre 10.5.
        assert_eq!(at(2.0).to_original([0.0, 0.0]), [10.5, 20.5]);
        // A quarter: four crop pixels per original pixel 10, centres 9.625 ... 10.375.
        assert_eq!(at(0.25).to_original([0.0, 0.0]), [9.625, 19.625]);
    }

    #[test]
    fn pasting_back_keeps_every_visible_pixel() {
        let observed = RgbaImage::from_fn(4, 4, |x, _| {
            image::Rgba([1, 2, 3, if x < 2 { 255 } else { 0 }])
        });
        let completed = RgbaImage::from_pixel(4, 4, image::Rgba([9, 9, 9, 255]));
        let out = paste_visible(&observed, &completed);
        assert_eq!(out.get_pixel(0, 0).0, [1, 2, 3, 255]);
        assert_eq!(out.get_pixel(3, 0).0, [9, 9, 9, 255]);
    }
}
