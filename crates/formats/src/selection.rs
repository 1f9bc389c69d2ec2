//! Which annotations get a 3D box: the reference code's rules, as configurable defaults,
//! and a recorded reason for every object that is not selected.

use serde::{Deserialize, Serialize};

use crate::coco::{Annotation, Image};
use crate::mask::{decode_segmentation, Mask, PixelBounds, RunLength};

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

/// The largest upscaling and opening a submission may ask for: the opening's cost grows
/// with both, and the reference's are 4 and 7.
pub const MAX_UPSCALE: u32 = 16;
pub const MAX_OPENING_PX: u32 = 255;

/// A selection setting out of its range, named by its field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("`{field}` is {value}; it must be {range}")]
pub struct RuleError {
    pub field: &'static str,
    pub value: String,
    pub range: String,
}

impl SelectionRules {
    /// A setting no object could be selected under, or one whose opening would run
    /// without end, named by its field.
    pub fn check(&self) -> Result<(), RuleError> {
        let out = |field, value: &dyn std::fmt::Display, range: String| RuleError {
            field,
            value: value.to_string(),
            range,
        };
        if !(1..=MAX_UPSCALE).contains(&self.upscale) {
            return Err(out("upscale", &self.upscale, format!("1 to {MAX_UPSCALE}")));
        }
        if !(1..=MAX_OPENING_PX).contains(&self.opening_px) {
            return Err(out(
                "opening_px",
                &self.opening_px,
                format!("1 to {MAX_OPENING_PX}"),
            ));
        }
        if !(0.0..=1.0).contains(&self.min_vertical_fraction) {
            return Err(out(
                "min_vertical_fraction",
                &self.min_vertical_fraction,
                "0 to 1".into(),
            ));
        }
        Ok(())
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
    // Measured on the runs: no bitmap of the image, nor of the upscaled window.
    let needed = rules.min_vertical_fraction * f64::from(image.height);
    let extent = rle.vertical_extent();
    if f64::from(extent) <= needed {
        return Selection::Skipped(SkipReason::TooShort {
            vertical_extent_px: extent,
            needed_more_than_px: needed,
        });
    }
    let area = rle.area();
    if area < rules.min_area_px {
        return Selection::Skipped(SkipReason::TooSmall {
            area_px: area,
            needed_px: rules.min_area_px,
        });
    }
    let border = rle.border_band_count(rules.border_band_px);
    if border >= rules.max_border_pixels {
        return Selection::Skipped(SkipReason::Truncated {
            border_pixels: border,
            limit: rules.max_border_pixels,
        });
    }
    let opened_area = opened_area_of_runs(&rle, rules.upscale, rules.opening_px);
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
    let window = opening_window(b, mask.height, mask.width, upscale, opening_px);
    let (h, w) = (
        window.max_row - window.min_row + 1,
        window.max_col - window.min_col + 1,
    );
    let mut bits = Vec::with_capacity(h as usize * w as usize);
    for row in window.min_row..=window.max_row {
        for col in window.min_col..=window.max_col {
            bits.push(mask.get(row, col));
        }
    }
    open_crop(
        &Mask {
            height: h,
            width: w,
            bits,
        },
        upscale,
        opening_px,
    )
}

/// [`opened_area`] of a run-length mask, on the runs of each column of the window: no
/// bitmap. At x4 a bitmap of a large object's window is millions of pixels; its columns
/// are a few runs each. Equal to [`opened_area`] (the tests compare them).
pub fn opened_area_of_runs(rle: &RunLength, upscale: u32, opening_px: u32) -> u64 {
    let Some(b) = rle.bounds() else { return 0 };
    let window = opening_window(b, rle.height, rle.width, upscale, opening_px);
    let f = upscale.max(1);
    let k = opening_px.max(1);
    let width = window.max_col - window.min_col + 1;
    let height = (window.max_row - window.min_row + 1).saturating_mul(f);
    // The window's columns at the original resolution, rows already upscaled.
    let mut base: Vec<Vec<Run>> = vec![Vec::new(); width as usize];
    rle.for_each_set_segment(|col, r0, r1| {
        if col < window.min_col || col > window.max_col {
            return;
        }
        let (r0, r1) = (r0.max(window.min_row), r1.min(window.max_row + 1));
        if r0 >= r1 {
            return;
        }
        let run = Run(
            (r0 - window.min_row).saturating_mul(f),
            (r1 - window.min_row).saturating_mul(f),
        );
        let column = &mut base[(col - window.min_col) as usize];
        // Runs of one column arrive in order; a zero-length gap in the counts joins two.
        match column.last_mut() {
            Some(last) if last.1 == run.0 => last.1 = run.1,
            _ => column.push(run),
        }
    });
    let (before, after) = ((k - 1) / 2, k - 1 - (k - 1) / 2);
    // The square's min and max filters are separable: along columns on the runs, then
    // across columns. Upscaled column u is original column u / f, so neighbouring columns
    // whose windows cover the same original ones are equal: each such group is one run
    // list with a count.
    let eroded: Vec<Vec<Run>> = base
        .iter()
        .map(|c| erode_column(c, height, before, after))
        .collect();
    let full_width = width as usize * f as usize;
    let window_of = |u: usize| {
        (
            u.saturating_sub(before as usize),
            (u + after as usize).min(full_width - 1),
        )
    };
    let f = f as usize;
    let across_eroded = groups(full_width, |u| {
        let (a, b) = window_of(u);
        (a / f, b / f)
    });
    let dilated: Vec<(usize, Vec<Run>)> = across_eroded
        .iter()
        .map(|&(count, (first, last))| {
            let runs = (first + 1..=last)
                .fold(eroded[first].clone(), |acc, c| intersect(&acc, &eroded[c]));
            (count, dilate_column(&runs, height, before, after))
        })
        .collect();
    // The group of each upscaled column, then the groups each window covers.
    let group_of: Vec<usize> = dilated
        .iter()
        .enumerate()
        .flat_map(|(g, &(count, _))| std::iter::repeat_n(g, count))
        .collect();
    groups(full_width, |u| {
        let (a, b) = window_of(u);
        (group_of[a], group_of[b])
    })
    .into_iter()
    .map(|(count, (first, last))| {
        count as u64
            * union_length(
                dilated[first..=last]
                    .iter()
                    .flat_map(|(_, r)| r.iter().copied()),
            )
    })
    .sum()
}

/// Consecutive indices `0..n` with equal keys, as (how many, key).
fn groups(n: usize, key: impl Fn(usize) -> (usize, usize)) -> Vec<(usize, (usize, usize))> {
    let mut out: Vec<(usize, (usize, usize))> = Vec::new();
    for u in 0..n {
        let k = key(u);
        match out.last_mut() {
            Some((count, last)) if *last == k => *count += 1,
            _ => out.push((1, k)),
        }
    }
    out
}

/// Set rows `[.0, .1)` of one column.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Run(u32, u32);

/// A row survives when every row of its window inside the column is set (OpenCV's rule:
/// beyond the edge counts as set, so a run touching an edge keeps that end).
fn erode_column(runs: &[Run], height: u32, before: u32, after: u32) -> Vec<Run> {
    runs.iter()
        .filter_map(|&Run(a, b)| {
            let start = if a == 0 { 0 } else { a.saturating_add(before) };
            let end = if b == height {
                height
            } else {
                b.saturating_sub(after)
            };
            (start < end).then_some(Run(start, end))
        })
        .collect()
}

/// A row is set when any row of its window is (beyond the edge counts as unset).
fn dilate_column(runs: &[Run], height: u32, before: u32, after: u32) -> Vec<Run> {
    let mut out: Vec<Run> = Vec::with_capacity(runs.len());
    for &Run(a, b) in runs {
        let run = Run(
            a.saturating_sub(after),
            b.saturating_add(before).min(height),
        );
        match out.last_mut() {
            Some(last) if last.1 >= run.0 => last.1 = last.1.max(run.1),
            _ => out.push(run),
        }
    }
    out
}

fn intersect(x: &[Run], y: &[Run]) -> Vec<Run> {
    let (mut i, mut j) = (0, 0);
    let mut out = Vec::new();
    while i < x.len() && j < y.len() {
        let (start, end) = (x[i].0.max(y[j].0), x[i].1.min(y[j].1));
        if start < end {
            out.push(Run(start, end));
        }
        if x[i].1 < y[j].1 {
            i += 1;
        } else {
            j += 1;
        }
    }
    out
}

/// Rows covered by the union of runs.
fn union_length(runs: impl Iterator<Item = Run>) -> u64 {
    let mut all: Vec<Run> = runs.collect();
    all.sort_unstable_by_key(|r| r.0);
    let mut total = 0u64;
    let mut current: Option<Run> = None;
    for r in all {
        current = match current {
            Some(c) if r.0 <= c.1 => Some(Run(c.0, c.1.max(r.1))),
            Some(c) => {
                total += u64::from(c.1 - c.0);
                Some(r)
            }
            None => Some(r),
        };
    }
    total + current.map_or(0, |c| u64::from(c.1 - c.0))
}

fn opening_window(
    b: PixelBounds,
    height: u32,
    width: u32,
    upscale: u32,
    opening_px: u32,
) -> PixelBounds {
    let margin = opening_px.div_ceil(upscale.max(1)) + 1;
    PixelBounds {
        min_row: b.min_row.saturating_sub(margin),
        min_col: b.min_col.saturating_sub(margin),
        max_row: b.max_row.saturating_add(margin).min(height - 1),
        max_col: b.max_col.saturating_add(margin).min(width - 1),
    }
}

fn open_crop(crop: &Mask, upscale: u32, opening_px: u32) -> u64 {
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

    /// The run-length measurements equal the bitmap's on seeded random masks: polygons
    /// through pycocotools' rasteriser (touching borders, split into pieces) and raw runs
    /// (whole columns, one-pixel runs, a mask that is all set).
    #[test]
    fn measures_on_runs_equal_the_bitmaps() {
        use rand::{Rng, SeedableRng};
        const SEED: u64 = 20261224;
        eprintln!("seed {SEED}");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(SEED);
        let (mut checked, mut partly_opened) = (0, 0);
        for case in 0..400 {
            let (h, w) = (rng.gen_range(1..60u32), rng.gen_range(1..60u32));
            let rle = if case % 2 == 0 {
                let polygons = (0..rng.gen_range(1..3))
                    .map(|_| {
                        (0..rng.gen_range(3..8))
                            .flat_map(|_| {
                                [
                                    rng.gen_range(-5.0..f64::from(w) + 5.0),
                                    rng.gen_range(-5.0..f64::from(h) + 5.0),
                                ]
                            })
                            .collect()
                    })
                    .collect();
                decode_segmentation(&Segmentation::Polygons(polygons), h, w).unwrap()
            } else {
                let total = h * w;
                let mut counts = Vec::new();
                let mut left = total;
                while left > 0 {
                    let run = match rng.gen_range(0..4) {
                        0 => 0,
                        1 => 1,
                        2 => h.min(left),
                        _ => rng.gen_range(1..=left.min(3 * h)),
                    }
                    .min(left);
                    counts.push(run);
                    left -= run;
                }
                if case % 10 == 1 {
                    counts = vec![0, total];
                }
                RunLength {
                    height: h,
                    width: w,
                    counts,
                }
            };
            let mask = rle.to_mask();
            assert_eq!(rle.bounds(), mask.bounds(), "case {case}");
            assert_eq!(rle.vertical_extent(), mask.vertical_extent(), "case {case}");
            assert_eq!(rle.area(), mask.area(), "case {case}");
            for band in [0, 1, 3, 10, 70] {
                assert_eq!(
                    rle.border_band_count(band),
                    mask.border_band_count(band),
                    "case {case}, band {band}"
                );
            }
            for (up, k) in [(4, 7), (1, 3), (2, 1), (3, 10), (1, 1), (4, 8)] {
                let opened = opened_area_of_runs(&rle, up, k);
                assert_eq!(
                    opened,
                    opened_area(&mask, up, k),
                    "case {case}, x{up}, {k}x{k}"
                );
                // Openings that remove some but not all of the mask, or the test is idle.
                partly_opened +=
                    usize::from(opened > 0 && opened < mask.area() * u64::from(up * up));
            }
            if mask.bounds().is_some() {
                checked += 1;
            }
        }
        // Most cases have set pixels: the comparisons above are not of empty masks.
        assert!(checked > 300, "only {checked} non-empty masks");
        assert!(
            partly_opened > 500,
            "only {partly_opened} openings that changed a mask"
        );
    }
}
