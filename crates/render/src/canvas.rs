//! An RGB canvas with the few primitives the pictures need: lines (solid or dashed, with
//! a width), filled rectangles, and text from an embedded 8x8 bitmap font (`font8x8`), so
//! nothing has to be downloaded or installed for labels to be readable.

use font8x8::{UnicodeFonts, BASIC_FONTS};

pub type Rgb = [u8; 3];

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Canvas {
    pub width: u32,
    pub height: u32,
    /// Row-major pixels.
    pub pixels: Vec<Rgb>,
}

impl Canvas {
    pub fn new(width: u32, height: u32, background: Rgb) -> Self {
        Self {
            width,
            height,
            pixels: vec![background; width as usize * height as usize],
        }
    }

    pub fn from_pixels(width: u32, height: u32, pixels: Vec<Rgb>) -> Option<Self> {
        (pixels.len() == width as usize * height as usize).then_some(Self {
            width,
            height,
            pixels,
        })
    }

    #[inline]
    pub fn get(&self, x: i64, y: i64) -> Option<Rgb> {
        (x >= 0 && y >= 0 && x < i64::from(self.width) && y < i64::from(self.height))
            .then(|| self.pixels[y as usize * self.width as usize + x as usize])
    }

    /// Blends `color` over the pixel with opacity `alpha` in [0, 1].
    #[inline]
    pub fn blend(&mut self, x: i64, y: i64, color: Rgb, alpha: f64) {
        if x < 0 || y < 0 || x >= i64::from(self.width) || y >= i64::from(self.height) {
            return;
        }
        let p = &mut self.pixels[y as usize * self.width as usize + x as usize];
        for k in 0..3 {
            p[k] = (f64::from(p[k]) * (1.0 - alpha) + f64::from(color[k]) * alpha).round() as u8;
        }
    }

    /// A line of `width` pixels; `dash` = Some((on, off)) in pixels draws it dashed.
    pub fn line(
        &mut self,
        a: (f64, f64),
        b: (f64, f64),
        color: Rgb,
        width: f64,
        dash: Option<(f64, f64)>,
        alpha: f64,
    ) {
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let len = (dx * dx + dy * dy).sqrt();
        if !len.is_finite() {
            return;
        }
        let steps = (len * 2.0).ceil().max(1.0) as usize;
        let r = (width / 2.0).max(0.5);
        let ri = r.ceil() as i64;
        let mut last: Option<(i64, i64)> = None;
        for s in 0..=steps {
            let t = s as f64 / steps as f64;
            if let Some((on, off)) = dash {
                if (t * len) % (on + off) >= on {
                    continue;
                }
            }
            let (x, y) = (a.0 + dx * t, a.1 + dy * t);
            let c = (x.round() as i64, y.round() as i64);
            if last == Some(c) {
                continue;
            }
            last = Some(c);
            for oy in -ri..=ri {
                for ox in -ri..=ri {
                    if ((ox * ox + oy * oy) as f64) <= r * r {
                        self.blend(c.0 + ox, c.1 + oy, color, alpha);
                    }
                }
            }
        }
    }

    pub fn fill_rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, color: Rgb, alpha: f64) {
        for y in y0.max(0)..y1.min(i64::from(self.height)) {
            for x in x0.max(0)..x1.min(i64::from(self.width)) {
                self.blend(x, y, color, alpha);
            }
        }
    }

    /// Text with its top-left at (x, y), each glyph 8 x 8 pixels times `scale`, on a
    /// translucent dark plate so it reads over any photo.
    pub fn text(&mut self, x: i64, y: i64, text: &str, color: Rgb, scale: i64) {
        let w = 8 * scale * text.chars().count() as i64;
        self.fill_rect(
            x - scale,
            y - scale,
            x + w + scale,
            y + 8 * scale + scale,
            [0, 0, 0],
            0.6,
        );
        for (i, ch) in text.chars().enumerate() {
            let glyph = BASIC_FONTS
                .get(ch)
                .or_else(|| BASIC_FONTS.get('?'))
                .unwrap_or([0; 8]);
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits & (1 << col) != 0 {
                        let gx = x + (i as i64 * 8 + col) * scale;
                        let gy = y + row as i64 * scale;
                        self.fill_rect(gx, gy, gx + scale, gy + scale, color, 1.0);
                    }
                }
            }
        }
    }
}

/// A distinct, saturated colour per category id.
pub fn category_color(id: u64) -> Rgb {
    const PALETTE: [Rgb; 12] = [
        [230, 25, 75],
        [60, 180, 75],
        [255, 225, 25],
        [0, 130, 200],
        [245, 130, 48],
        [145, 30, 180],
        [70, 240, 240],
        [240, 50, 230],
        [210, 245, 60],
        [250, 190, 212],
        [0, 128, 128],
        [170, 110, 40],
    ];
    PALETTE[(id.wrapping_mul(2_654_435_761) % PALETTE.len() as u64) as usize]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_dashes_and_text_touch_the_right_pixels() {
        let mut c = Canvas::new(100, 50, [0, 0, 0]);
        c.line((10.0, 10.0), (90.0, 10.0), [255, 0, 0], 1.0, None, 1.0);
        assert_eq!(c.get(50, 10), Some([255, 0, 0]));
        assert_eq!(c.get(50, 20), Some([0, 0, 0]));
        let mut d = Canvas::new(100, 50, [0, 0, 0]);
        d.line(
            (0.0, 20.0),
            (99.0, 20.0),
            [0, 255, 0],
            1.0,
            Some((4.0, 4.0)),
            1.0,
        );
        let lit = (0..100)
            .filter(|&x| d.get(x, 20) == Some([0, 255, 0]))
            .count();
        assert!((35..=65).contains(&lit), "{lit}");
        let mut t = Canvas::new(100, 50, [0, 0, 0]);
        t.text(2, 2, "AB", [255, 255, 255], 2);
        assert!(t.pixels.iter().filter(|p| **p == [255, 255, 255]).count() > 20);
    }
}
