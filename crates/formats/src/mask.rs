//! Binary masks: COCO segmentations decoded exactly as pycocotools does, and the operations
//! object selection needs.
//!
//! Run-length coding and polygon rasterisation come from the `hotcoco` crate, which
//! reproduces pycocotools' `maskApi.c` (including its polygon scan conversion); the tests
//! check that against fixtures made by pycocotools itself. Everything else here works on a
//! row-major bitmap, la3d's image layout.

use hotcoco::mask as rle_codec;
use hotcoco::Rle;
use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum MaskError {
    #[error("RLE counts sum to {sum} but the mask is {height}x{width} = {expected} pixels")]
    CountsMismatch {
        height: u32,
        width: u32,
        expected: u64,
        sum: u64,
    },
    #[error("compressed RLE string is malformed: {0}")]
    BadString(String),
    #[error("polygon {index} has {len} coordinates; it needs an even number, at least 6")]
    BadPolygon { index: usize, len: usize },
    #[error("mask size {height}x{width} is invalid: {message}")]
    BadSize {
        height: u32,
        width: u32,
        message: String,
    },
}

/// A COCO `segmentation`, as stored (and serialised back in the same COCO form).
#[derive(Debug, Clone, PartialEq)]
pub enum Segmentation {
    /// One or more polygons, each a flat list `x0, y0, x1, y1, ...` in pixels.
    Polygons(Vec<Vec<f64>>),
    /// Uncompressed RLE: column-major run lengths starting with a run of zeros.
    Counts {
        height: u32,
        width: u32,
        counts: Vec<u32>,
    },
    /// Compressed RLE: pycocotools' string coding of the same runs.
    Compressed {
        height: u32,
        width: u32,
        counts: String,
    },
}

/// Column-major run lengths, as COCO and pycocotools store masks.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunLength {
    pub height: u32,
    pub width: u32,
    pub counts: Vec<u32>,
}

impl RunLength {
    fn from_hotcoco(r: Rle) -> Self {
        Self {
            height: r.h,
            width: r.w,
            counts: r.counts,
        }
    }

    fn to_hotcoco(&self) -> Rle {
        Rle {
            h: self.height,
            w: self.width,
            counts: self.counts.clone(),
        }
    }

    /// Checks that the runs cover the image exactly.
    pub fn validate(&self) -> Result<(), MaskError> {
        let sum: u64 = self.counts.iter().map(|&c| u64::from(c)).sum();
        let expected = u64::from(self.height) * u64::from(self.width);
        if sum != expected {
            return Err(MaskError::CountsMismatch {
                height: self.height,
                width: self.width,
                expected,
                sum,
            });
        }
        Ok(())
    }

    /// pycocotools' compressed string.
    pub fn to_compressed_string(&self) -> String {
        rle_codec::rle_to_string(&self.to_hotcoco())
    }

    pub fn area(&self) -> u64 {
        self.counts
            .iter()
            .skip(1)
            .step_by(2)
            .map(|&c| u64::from(c))
            .sum()
    }

    /// pycocotools' `toBbox`: `[x, y, w, h]` in pixels.
    pub fn bbox_xywh(&self) -> [f64; 4] {
        rle_codec::to_bbox(&self.to_hotcoco())
    }

    /// Calls `f(col, first_row, end_row)` for every column piece of every set run, in
    /// order. Selection measures masks this way: a full-image bitmap per object cost a
    /// COCO-train submission most of its 1.25 ms per object. Runs past `height * width`
    /// (counts not validated) are cut there.
    pub fn for_each_set_segment(&self, mut f: impl FnMut(u32, u32, u32)) {
        let h = u64::from(self.height);
        let total = h * u64::from(self.width);
        let mut pos = 0u64;
        for (i, &c) in self.counts.iter().enumerate() {
            let (mut start, end) = (pos, (pos + u64::from(c)).min(total));
            pos += u64::from(c);
            if i % 2 == 1 {
                while start < end {
                    let col = start / h;
                    let seg_end = end.min((col + 1) * h);
                    // Each value is below `height` or `width`, both u32.
                    f(
                        col as u32,
                        (start - col * h) as u32,
                        (seg_end - col * h) as u32,
                    );
                    start = seg_end;
                }
            }
            if pos >= total {
                break;
            }
        }
    }

    /// Inclusive bounds of the set pixels, without decoding the mask.
    pub fn bounds(&self) -> Option<PixelBounds> {
        let mut b: Option<PixelBounds> = None;
        self.for_each_set_segment(|col, r0, r1| b = Some(PixelBounds::grow(b, col, r0, r1 - 1)));
        b
    }

    /// Rows spanned by the set pixels (0 for an empty mask), as [`Mask::vertical_extent`].
    pub fn vertical_extent(&self) -> u32 {
        PixelBounds::rows(self.bounds())
    }

    /// [`Mask::border_band_count`] on the runs.
    pub fn border_band_count(&self, band: u32) -> u64 {
        let (h, w) = (self.height, self.width);
        let overlap =
            |a0: u32, a1: u32, b0: u32, b1: u32| u64::from(a1.min(b1).saturating_sub(a0.max(b0)));
        let mut n = 0u64;
        self.for_each_set_segment(|col, r0, r1| {
            let len = u64::from(r1 - r0);
            n += overlap(r0, r1, 0, band) + overlap(r0, r1, h.saturating_sub(band), h);
            n += u64::from(col < band) * len + u64::from(col >= w.saturating_sub(band)) * len;
        });
        n
    }

    pub fn to_mask(&self) -> Mask {
        let col_major = rle_codec::decode(&self.to_hotcoco());
        let (h, w) = (self.height as usize, self.width as usize);
        let mut bits = vec![false; h * w];
        for x in 0..w {
            for y in 0..h {
                bits[y * w + x] = col_major[x * h + y] != 0;
            }
        }
        Mask {
            height: self.height,
            width: self.width,
            bits,
        }
    }
}

/// Decodes any COCO segmentation to run lengths for an image of `height` x `width`.
/// Polygons are rasterised separately and merged by union, as pycocotools' `annToRLE`.
pub fn decode_segmentation(
    segmentation: &Segmentation,
    height: u32,
    width: u32,
) -> Result<RunLength, MaskError> {
    let size_error = |e: hotcoco::Error| MaskError::BadSize {
        height,
        width,
        message: e.to_string(),
    };
    let rle = match segmentation {
        Segmentation::Polygons(polygons) => {
            for (index, p) in polygons.iter().enumerate() {
                if p.len() % 2 != 0 || p.len() < 6 || p.iter().any(|v| !v.is_finite()) {
                    return Err(MaskError::BadPolygon {
                        index,
                        len: p.len(),
                    });
                }
            }
            RunLength::from_hotcoco(
                rle_codec::fr_polys(polygons, height, width).map_err(size_error)?,
            )
        }
        Segmentation::Counts {
            height: h,
            width: w,
            counts,
        } => RunLength {
            height: *h,
            width: *w,
            counts: counts.clone(),
        },
        Segmentation::Compressed {
            height: h,
            width: w,
            counts,
        } => RunLength::from_hotcoco(
            rle_codec::rle_from_string(counts, *h, *w)
                .map_err(|e| MaskError::BadString(e.to_string()))?,
        ),
    };
    rle.validate()?;
    Ok(rle)
}

/// A row-major binary mask.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mask {
    pub height: u32,
    pub width: u32,
    pub bits: Vec<bool>,
}

/// Inclusive pixel bounds of a mask's set pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PixelBounds {
    pub min_col: u32,
    pub max_col: u32,
    pub min_row: u32,
    pub max_row: u32,
}

impl PixelBounds {
    /// `b` grown to hold rows `min_row..=max_row` of column `col`.
    fn grow(b: Option<Self>, col: u32, min_row: u32, max_row: u32) -> Self {
        match b {
            None => Self {
                min_col: col,
                max_col: col,
                min_row,
                max_row,
            },
            Some(p) => Self {
                min_col: p.min_col.min(col),
                max_col: p.max_col.max(col),
                min_row: p.min_row.min(min_row),
                max_row: p.max_row.max(max_row),
            },
        }
    }

    /// Rows the bounds span, 0 for none.
    fn rows(b: Option<Self>) -> u32 {
        b.map_or(0, |b| b.max_row - b.min_row + 1)
    }
}

impl Mask {
    pub fn new(height: u32, width: u32, bits: Vec<bool>) -> Result<Self, MaskError> {
        if bits.len() != height as usize * width as usize {
            return Err(MaskError::BadSize {
                height,
                width,
                message: format!("{} bits given", bits.len()),
            });
        }
        Ok(Self {
            height,
            width,
            bits,
        })
    }

    #[inline]
    pub fn get(&self, row: u32, col: u32) -> bool {
        self.bits[row as usize * self.width as usize + col as usize]
    }

    pub fn area(&self) -> u64 {
        self.bits.iter().filter(|b| **b).count() as u64
    }

    pub fn bounds(&self) -> Option<PixelBounds> {
        let w = self.width as usize;
        let mut b: Option<PixelBounds> = None;
        for (i, _) in self.bits.iter().enumerate().filter(|(_, v)| **v) {
            let (row, col) = ((i / w) as u32, (i % w) as u32);
            b = Some(PixelBounds::grow(b, col, row, row));
        }
        b
    }

    /// Rows spanned by set pixels (`max_row - min_row + 1`), 0 for an empty mask.
    pub fn vertical_extent(&self) -> u32 {
        PixelBounds::rows(self.bounds())
    }

    /// Set pixels in the four `band`-pixel strips along the border, summed (corner pixels
    /// count twice, as in the reference code).
    pub fn border_band_count(&self, band: u32) -> u64 {
        let (h, w) = (self.height, self.width);
        let mut n = 0u64;
        for row in 0..h {
            for col in 0..w {
                if !self.get(row, col) {
                    continue;
                }
                n += u64::from(row < band) + u64::from(row + band >= h);
                n += u64::from(col < band) + u64::from(col + band >= w);
            }
        }
        n
    }

    /// Nearest-neighbour upscaling by an integer factor.
    pub fn upscale_nearest(&self, factor: u32) -> Mask {
        let (h, w) = (self.height * factor, self.width * factor);
        let f = factor as usize;
        let mut bits = Vec::with_capacity(h as usize * w as usize);
        for row in 0..h as usize {
            let src = (row / f) * self.width as usize;
            for col in 0..w as usize {
                bits.push(self.bits[src + col / f]);
            }
        }
        Mask {
            height: h,
            width: w,
            bits,
        }
    }

    /// Morphological opening (erosion then dilation) with a `k x k` square, anchored at its
    /// centre, with OpenCV's border rule: outside the image counts as set for the erosion
    /// and as unset for the dilation, so the border itself erodes nothing.
    pub fn open_square(&self, k: u32) -> Mask {
        let eroded = self.square_filter(k, true);
        eroded.square_filter(k, false)
    }

    /// Erosion by a 3-pixel line, vertical (3x1) or horizontal (1x3), `iterations` times,
    /// with OpenCV's border rule (outside counts as set).
    pub fn erode_line(&self, vertical: bool, iterations: u32) -> Mask {
        let (h, w) = (self.height as i64, self.width as i64);
        let mut bits = self.bits.clone();
        for _ in 0..iterations {
            let src = bits.clone();
            let set =
                |r: i64, c: i64| r < 0 || c < 0 || r >= h || c >= w || src[(r * w + c) as usize];
            for r in 0..h {
                for c in 0..w {
                    let i = (r * w + c) as usize;
                    if src[i] {
                        bits[i] = if vertical {
                            set(r - 1, c) && set(r + 1, c)
                        } else {
                            set(r, c - 1) && set(r, c + 1)
                        };
                    }
                }
            }
        }
        Mask {
            height: self.height,
            width: self.width,
            bits,
        }
    }

    /// Pixels set in both masks (of the same size).
    pub fn and(&self, other: &Mask) -> Mask {
        Mask {
            height: self.height,
            width: self.width,
            bits: self
                .bits
                .iter()
                .zip(&other.bits)
                .map(|(a, b)| *a && *b)
                .collect(),
        }
    }

    /// Separable min (erode) or max (dilate) over a k x k window, via running counts.
    fn square_filter(&self, k: u32, erode: bool) -> Mask {
        let (h, w) = (self.height as usize, self.width as usize);
        let before = (k as usize - 1) / 2;
        let after = k as usize - 1 - before;
        // For erosion a pixel survives when no unset pixel is in the window; for dilation
        // it is set when any set pixel is. Count the "interesting" pixels in the window.
        let interesting = |v: bool| if erode { !v } else { v };
        let pass = |src: &[bool], len: usize, stride: usize, lines: usize, line_stride: usize| {
            let mut out = vec![false; src.len()];
            for line in 0..lines {
                let base = line * line_stride;
                let at = |i: usize| src[base + i * stride];
                let mut count = 0usize;
                // Window of position i covers [i - before, i + after], clipped to the line
                // (outside pixels are never interesting under OpenCV's border rule).
                for j in 0..after.min(len.saturating_sub(1)) + 1 {
                    if j < len && interesting(at(j)) {
                        count += 1;
                    }
                }
                for i in 0..len {
                    let hit = count > 0;
                    out[base + i * stride] = if erode { !hit } else { hit };
                    let enter = i + after + 1;
                    if enter < len && interesting(at(enter)) {
                        count += 1;
                    }
                    if i >= before && interesting(at(i - before)) {
                        count -= 1;
                    }
                }
            }
            out
        };
        let rows = pass(&self.bits, w, 1, h, w);
        let both = pass(&rows, h, w, w, 1);
        Mask {
            height: self.height,
            width: self.width,
            bits: both,
        }
    }

    /// Column-major run lengths of this mask.
    pub fn to_run_length(&self) -> RunLength {
        let (h, w) = (self.height as usize, self.width as usize);
        let mut col_major = vec![0u8; h * w];
        for y in 0..h {
            for x in 0..w {
                col_major[x * h + y] = u8::from(self.bits[y * w + x]);
            }
        }
        // Invariant: the buffer has exactly h * w entries, which is what encode checks;
        // sizes beyond u32 runs cannot arise from a Mask whose dimensions are u32 products
        // that already fit in memory, so fall back to an empty run list only in theory.
        match rle_codec::encode(&col_major, self.height, self.width) {
            Ok(r) => RunLength::from_hotcoco(r),
            Err(_) => RunLength {
                height: self.height,
                width: self.width,
                counts: vec![],
            },
        }
    }
}

impl serde::Serialize for Segmentation {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        #[derive(serde::Serialize)]
        struct Rle<'a, C> {
            size: [u32; 2],
            counts: &'a C,
        }
        match self {
            Segmentation::Polygons(p) => p.serialize(s),
            Segmentation::Counts {
                height,
                width,
                counts,
            } => Rle {
                size: [*height, *width],
                counts,
            }
            .serialize(s),
            Segmentation::Compressed {
                height,
                width,
                counts,
            } => Rle {
                size: [*height, *width],
                counts,
            }
            .serialize(s),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mask_from(rows: &[&str]) -> Mask {
        let h = rows.len() as u32;
        let w = rows[0].len() as u32;
        let bits = rows
            .iter()
            .flat_map(|r| r.chars().map(|c| c == '#'))
            .collect();
        Mask::new(h, w, bits).unwrap()
    }

    #[test]
    fn run_length_round_trip_and_column_major_order() {
        let m = mask_from(&["#..", "##.", "..."]);
        let r = m.to_run_length();
        // Column-major: column 0 = [1, 1, 0], column 1 = [0, 1, 0], column 2 = 0s.
        assert_eq!(r.counts, vec![0, 2, 2, 1, 4]);
        assert_eq!(r.area(), 3);
        assert_eq!(r.to_mask(), m);
        let s = r.to_compressed_string();
        let back = decode_segmentation(
            &Segmentation::Compressed {
                height: 3,
                width: 3,
                counts: s,
            },
            3,
            3,
        )
        .unwrap();
        assert_eq!(back, r);
        assert_eq!(r.bbox_xywh(), [0.0, 0.0, 2.0, 2.0]);
    }

    #[test]
    fn bad_counts_and_polygons_are_refused() {
        let bad = Segmentation::Counts {
            height: 2,
            width: 2,
            counts: vec![1, 2],
        };
        assert!(matches!(
            decode_segmentation(&bad, 2, 2),
            Err(MaskError::CountsMismatch { sum: 3, .. })
        ));
        let short = Segmentation::Polygons(vec![vec![0.0, 0.0, 1.0, 1.0]]);
        assert!(matches!(
            decode_segmentation(&short, 4, 4),
            Err(MaskError::BadPolygon { index: 0, len: 4 })
        ));
    }

    #[test]
    fn line_erosion_shrinks_along_its_axis_only() {
        // A 7-row x 5-column block in the middle of a 11 x 9 image.
        let mut bits = vec![false; 11 * 9];
        for r in 2..9 {
            for c in 2..7 {
                bits[r * 9 + c] = true;
            }
        }
        let m = Mask::new(11, 9, bits).unwrap();
        let v = m.erode_line(true, 2);
        assert_eq!(
            v.bounds()
                .map(|b| (b.min_row, b.max_row, b.min_col, b.max_col)),
            Some((4, 6, 2, 6))
        );
        let h = m.erode_line(false, 1);
        assert_eq!(
            h.bounds()
                .map(|b| (b.min_row, b.max_row, b.min_col, b.max_col)),
            Some((2, 8, 3, 5))
        );
        assert_eq!(v.and(&h).area(), 3 * 3);
        // The image border erodes nothing.
        let full = Mask::new(3, 3, vec![true; 9]).unwrap();
        assert_eq!(full.erode_line(true, 5).area(), 9);
    }

    #[test]
    fn bounds_extent_and_border_bands() {
        let m = mask_from(&["....", ".##.", ".#..", "...."]);
        assert_eq!(m.vertical_extent(), 2);
        assert_eq!(m.area(), 3);
        assert_eq!(m.border_band_count(1), 0);
        let corner = mask_from(&["#...", "....", "....", "...."]);
        // The corner pixel is in the top and the left band.
        assert_eq!(corner.border_band_count(1), 2);
        assert_eq!(corner.border_band_count(10), 4);
    }

    #[test]
    fn upscale_and_open() {
        let m = mask_from(&["#.", ".."]);
        let up = m.upscale_nearest(4);
        assert_eq!((up.height, up.width, up.area()), (8, 8, 16));
        assert!(up.get(3, 3) && !up.get(4, 4));
        // A 4x4 block survives a 3x3 opening, a 2x2 one does not.
        let block = mask_from(&[
            "........", ".####...", ".####...", ".####...", ".####...", "........", "......##",
            "......##",
        ]);
        let opened = block.open_square(3);
        // Touching the border: outside counts as set for the erosion, so the 2x2 corner
        // block survives a 3x3 opening there, beside the 4x4 block.
        assert_eq!(opened.area(), 16 + 4);
        assert!(opened.get(6, 6) && opened.get(7, 7) && opened.get(1, 1) && !opened.get(0, 0));
        let thin = mask_from(&["........", "########", "........"]);
        assert_eq!(thin.open_square(3).area(), 0);
    }
}
