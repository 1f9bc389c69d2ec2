//! Which annotations get a 3D box: the reference code's rules, as configurable defaults,
//! and a recorded reason for every object that is not selected.

use serde::{Deserialize, Serialize};

use crate::coco::{Annotation, Image};
use crate::mask::{decode_segmentation, Mask, RunLength};

/// The reference code's selection rules; every number is a setting.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SelectionRules {
    pub skip_crowd: bool,
    /// Keep only masks whose vertical extent (rows spanned) exceeds this fraction of the
    /// image height.
    pub min_vertical_fraction: f64,
    /// Keep only masks of at least this many pixels.
    pub min_area_px: u64,
    /// Width of the four border bands, pixels.
    pub border_band_px: u32,
    /// Truncated when this many mask pixels (or more) fall in the bands, summed.
    pub max_border_pixels: u64,
    /// Integer upscaling (nearest) before the opening.
    pub upscale: u32,
    /// Side of the square structuring element of the opening, at the upscaled resolution.
    pub opening_px: u32,
    /// Keep only masks with at least this many pixels left after the opening, at the
    /// upscaled resolution (6400 = 400 px at the original resolution).
    pub min_opened_area_px: u64,
}

impl Default for SelectionRules {
    fn default() -> Self {
        Self {
            skip_crowd: true,
            min_vertical_fraction: 0.0625,
            min_area_px: 100,
            border_band_px: 10,
            max_border_pixels: 10,
            upscale: 4,
            opening_px: 7,
            min_opened_area_px: 6400,
        }
    }
}

/// Why an annotation got no 3D box at selection.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum SkipReason {
    Crowd,
    NoMask,
    BadMask {
        message: String,
    },
    TooShort {
        vertical_extent_px: u32,
        needed_more_than_px: f64,
    },
    TooSmall {
        area_px: u64,
        needed_px: u64,
    },
    Truncated {
        border_pixels: u64,
        limit: u64,
    },
    TooSmallAfterOpening {
        opened_area_px: u64,
        needed_px: u64,
    },
}

impl SkipReason {
    /// A stable code for grouping (`crowd`, `too_small`, `truncated`, ...).
    pub fn code(&self) -> &'static str {
        match self {
            SkipReason::Crowd => "crowd",
            SkipReason::NoMask => "no_mask",
            SkipReason::BadMask { .. } => "bad_mask",
            SkipReason::TooShort { .. } => "too_short",
            SkipReason::TooSmall { .. } => "too_small",
            SkipReason::Truncated { .. } => "truncated",
            SkipReason::TooSmallAfterOpening { .. } => "too_small_after_opening",
        }
    }
}

/// The outcome for one annotation.
#[derive(Debug, Clone, PartialEq)]
pub enum Selection {
    Selected { mask: RunLength },
    Skipped(SkipReason),
}

/// Applies the rules to one annotation of `image`, in the reference's order.
pub fn select(annotation: &Annotation, image: &Image, rules: &SelectionRules) -> Selection {
    if rules.skip_crowd && annotation.iscrowd {
        return Selection::Skipped(SkipReason::Crowd);
    }
    let Some(segmentation) = &annotation.segmentation else {
        return Selection::Skipped(SkipReason::NoMask);
    };
    let rle = match decode_segmentation(segmentation, image.height, image.width) {
        Ok(r) => r,
        Err(e) => {
            return Selection::Skipped(SkipReason::BadMask {
                message: e.to_string(),
            })
        }
    };
    let mask = rle.to_mask();
    let needed = rules.min_vertical_fraction * f64::from(image.height);
    let extent = mask.vertical_extent();
    if f64::from(extent) <= needed {
        return Selection::Skipped(SkipReason::TooShort {
            vertical_extent_px: extent,
            needed_more_than_px: needed,
        });
    }
    let area = mask.area();
    if area < rules.min_area_px {
        return Selection::Skipped(SkipReason::TooSmall {
            area_px: area,
            needed_px: rules.min_area_px,
        });
    }
    let border = mask.border_band_count(rules.border_band_px);
    if border >= rules.max_border_pixels {
        return Selection::Skipped(SkipReason::Truncated {
            border_pixels: border,
            limit: rules.max_border_pixels,
        });
    }
    let opened_area = opened_area(&mask, rules.upscale, rules.opening_px);
    if opened_area < rules.min_opened_area_px {
        return Selection::Skipped(SkipReason::TooSmallAfterOpening {
            opened_area_px: opened_area,
            needed_px: rules.min_opened_area_px,
        });
    }
    Selection::Selected { mask: rle }
}

/// Area left after upscaling and opening, computed on the mask's bounding box grown by
/// the structuring element, which gives the same count as the whole image (the opening
/// is local, and the margin keeps crop edges from acting like image borders).
pub fn opened_area(mask: &Mask, upscale: u32, opening_px: u32) -> u64 {
    let Some(b) = mask.bounds() else { return 0 };
    let margin = opening_px.div_ceil(upscale.max(1)) + 1;
    let (r0, c0) = (
        b.min_row.saturating_sub(margin),
        b.min_col.saturating_sub(margin),
    );
    let r1 = (b.max_row + margin).min(mask.height - 1);
    let c1 = (b.max_col + margin).min(mask.width - 1);
    let (h, w) = (r1 - r0 + 1, c1 - c0 + 1);
    let mut bits = Vec::with_capacity(h as usize * w as usize);
    for row in r0..=r1 {
        for col in c0..=c1 {
            bits.push(mask.get(row, col));
        }
    }
    let crop = Mask {
        height: h,
        width: w,
        bits,
    };
    crop.upscale_nearest(upscale.max(1))
        .open_square(opening_px.max(1))
        .area()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mask::Segmentation;

    fn image() -> Image {
        Image {
            id: 1,
            file_name: "a.jpg".into(),
            width: 200,
            height: 160,
            k: None,
        }
    }

    fn square(x0: f64, y0: f64, side: f64, crowd: bool) -> Annotation {
        Annotation {
            id: 1,
            image_id: 1,
            category_id: 1,
            bbox: vec![x0, y0, side, side],
            area: side * side,
            iscrowd: crowd,
            segmentation: Some(Segmentation::Polygons(vec![vec![
                x0,
                y0,
                x0 + side,
                y0,
                x0 + side,
                y0 + side,
                x0,
                y0 + side,
            ]])),
        }
    }

    fn narrow_poly() -> Option<Segmentation> {
        Some(Segmentation::Polygons(vec![vec![
            50.0, 50.0, 56.0, 50.0, 56.0, 61.0, 50.0, 61.0,
        ]]))
    }

    fn code(a: &Annotation) -> &'static str {
        match select(a, &image(), &SelectionRules::default()) {
            Selection::Selected { .. } => "selected",
            Selection::Skipped(r) => r.code(),
        }
    }

    #[test]
    fn every_rule_has_its_reason() {
        assert_eq!(code(&square(50.0, 50.0, 40.0, false)), "selected");
        assert_eq!(code(&square(50.0, 50.0, 40.0, true)), "crowd");
        // 160 * 0.0625 = 10 rows: a 9-row mask is too short.
        assert_eq!(code(&square(50.0, 50.0, 8.0, false)), "too_short");
        // 10 x 11 = 110 px passes the area rule but is too small after the opening
        // (40 x 44 = 1,760 < 6,400 at x4); 6 x 11 = 66 px fails the area rule.
        let mut wide = square(50.0, 50.0, 12.0, false);
        wide.segmentation = Some(Segmentation::Polygons(vec![vec![
            50.0, 50.0, 60.0, 50.0, 60.0, 61.0, 50.0, 61.0,
        ]]));
        assert_eq!(code(&wide), "too_small_after_opening");
        let mut narrow = square(50.0, 50.0, 12.0, false);
        narrow.segmentation = narrow_poly();
        assert_eq!(code(&narrow), "too_small");
        assert_eq!(code(&square(0.0, 50.0, 40.0, false)), "truncated");
        let mut none = square(50.0, 50.0, 40.0, false);
        none.segmentation = None;
        assert_eq!(code(&none), "no_mask");
        // A one-pixel line of 130 px passes the area rule; at x4 it is 4 px wide and the
        // 7x7 opening removes it entirely.
        let mut sliver = square(50.0, 50.0, 40.0, false);
        sliver.segmentation = Some(Segmentation::Polygons(vec![vec![
            50.0, 15.0, 51.0, 15.0, 51.0, 145.0, 50.0, 145.0,
        ]]));
        assert_eq!(code(&sliver), "too_small_after_opening");
        let mask = decode_segmentation(sliver.segmentation.as_ref().unwrap(), 160, 200)
            .unwrap()
            .to_mask();
        assert!(mask.area() >= 100);
        assert_eq!(opened_area(&mask, 4, 7), 0);
    }

    #[test]
    fn cropped_opening_equals_full_image_opening() {
        let a = square(20.0, 30.0, 25.0, false);
        let rle = decode_segmentation(a.segmentation.as_ref().unwrap(), 160, 200).unwrap();
        let mask = rle.to_mask();
        let full = mask.upscale_nearest(4).open_square(7).area();
        assert_eq!(opened_area(&mask, 4, 7), full);
        // At the border too, where the image edge keeps pixels from eroding.
        let b = square(0.0, 0.0, 25.0, false);
        let mask = decode_segmentation(b.segmentation.as_ref().unwrap(), 160, 200)
            .unwrap()
            .to_mask();
        assert_eq!(
            opened_area(&mask, 4, 7),
            mask.upscale_nearest(4).open_square(7).area()
        );
    }
}
