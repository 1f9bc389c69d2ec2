//! Stand-ins that need no model, so a run works with only depth and meshes: Lanczos
//! super-resolution (the `image` crate's Lanczos3 filter) and no amodal completion (the
//! crop is passed on as observed, as the paper's ablation "without amodal completion"
//! does).

use image::imageops::{resize, FilterType};

use crate::{AmodalCompletionModel, ModelError, RgbImage, RgbaImage, SuperResolutionModel};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LanczosUpscale {
    pub factor: u32,
}

impl Default for LanczosUpscale {
    fn default() -> Self {
        Self { factor: 4 }
    }
}

impl SuperResolutionModel for LanczosUpscale {
    fn factor(&self) -> u32 {
        self.factor
    }

    fn upscale(&self, image: &RgbImage) -> Result<RgbImage, ModelError> {
        let (w, h) = image.dimensions();
        Ok(resize(
            image,
            w * self.factor,
            h * self.factor,
            FilterType::Lanczos3,
        ))
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NoAmodalCompletion;

impl AmodalCompletionModel for NoAmodalCompletion {
    fn complete(&self, crop: &RgbaImage, _prompt: &str) -> Result<RgbaImage, ModelError> {
        Ok(crop.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lanczos_keeps_flat_regions_and_the_size_is_four_times() {
        let img = RgbImage::from_fn(20, 10, |x, _| {
            if x < 10 {
                image::Rgb([200, 10, 50])
            } else {
                image::Rgb([20, 240, 90])
            }
        });
        let up = LanczosUpscale::default().upscale(&img).unwrap();
        assert_eq!(up.dimensions(), (80, 40));
        // Far from the edge, flat colour stays flat (Lanczos weights sum to one).
        assert_eq!(up.get_pixel(8, 20).0, [200, 10, 50]);
        assert_eq!(up.get_pixel(75, 20).0, [20, 240, 90]);
        // The edge stays where it was: left of x = 40 is the left colour's side.
        assert!(up.get_pixel(37, 20).0[0] > 150 && up.get_pixel(42, 20).0[0] < 70);
    }
}
