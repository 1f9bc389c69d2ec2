//! `GET /v1/datasets/{id}/images/{image}/points`: a scene's coloured points, compact for the
//! review page (`Float32Array` and `Uint8Array` views straight over the bytes, no parsing).
//!
//! Layout, little-endian: the magic `LA3DPTS1` (8 bytes); the image's width, height, the
//! sampling stride in pixels and the point count (4 x u32); `K` in pixels, row-major
//! (9 x f64); then `count` x `[x, y, z]` f32 metres in the camera frame (OpenCV axes); then
//! `count` x `[r, g, b]` u8. The header is 96 bytes, so both arrays start aligned.

use thiserror::Error;

pub const POINTS_MAGIC: &[u8; 8] = b"LA3DPTS1";
pub const POINTS_HEADER_BYTES: usize = 96;

/// A scene's points as the page draws them.
#[derive(Debug, Clone, PartialEq)]
pub struct PointCloud {
    pub width: u32,
    pub height: u32,
    /// Every `stride`-th pixel of every `stride`-th row.
    pub stride: u32,
    pub k: [[f64; 3]; 3],
    pub positions: Vec<[f32; 3]>,
    pub colours: Vec<[u8; 3]>,
}

#[derive(Debug, Error, PartialEq, Eq)]
pub enum PointsError {
    #[error("not a point cloud: the magic is not LA3DPTS1")]
    Magic,
    #[error("point cloud of {got} bytes: {count} points need {expected}")]
    Length {
        count: u64,
        expected: u64,
        got: usize,
    },
    #[error("point cloud: {positions} positions but {colours} colours")]
    Mismatch { positions: usize, colours: usize },
    #[error("point cloud: {0} points do not fit the format's u32 count")]
    TooMany(usize),
}

impl PointCloud {
    pub fn to_bytes(&self) -> Result<Vec<u8>, PointsError> {
        if self.positions.len() != self.colours.len() {
            return Err(PointsError::Mismatch {
                positions: self.positions.len(),
                colours: self.colours.len(),
            });
        }
        let count = u32::try_from(self.positions.len())
            .map_err(|_| PointsError::TooMany(self.positions.len()))?;
        let mut out = Vec::with_capacity(POINTS_HEADER_BYTES + self.positions.len() * 15);
        out.extend_from_slice(POINTS_MAGIC);
        for v in [self.width, self.height, self.stride, count] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        for v in self.k.iter().flatten() {
            out.extend_from_slice(&v.to_le_bytes());
        }
        for p in &self.positions {
            for v in p {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        for c in &self.colours {
            out.extend_from_slice(c);
        }
        Ok(out)
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Self, PointsError> {
        if bytes.len() < POINTS_HEADER_BYTES || &bytes[..8] != POINTS_MAGIC {
            return Err(PointsError::Magic);
        }
        let u32_at = |i: usize| {
            let mut b = [0u8; 4];
            b.copy_from_slice(&bytes[i..i + 4]);
            u32::from_le_bytes(b)
        };
        let (width, height, stride, count) = (u32_at(8), u32_at(12), u32_at(16), u32_at(20));
        let expected = POINTS_HEADER_BYTES as u64 + u64::from(count) * 15;
        if bytes.len() as u64 != expected {
            return Err(PointsError::Length {
                count: u64::from(count),
                expected,
                got: bytes.len(),
            });
        }
        let mut k = [[0.0; 3]; 3];
        for (i, v) in k.iter_mut().flatten().enumerate() {
            let mut b = [0u8; 8];
            b.copy_from_slice(&bytes[24 + 8 * i..32 + 8 * i]);
            *v = f64::from_le_bytes(b);
        }
        let n = count as usize;
        let floats = &bytes[POINTS_HEADER_BYTES..POINTS_HEADER_BYTES + 12 * n];
        let positions = floats
            .chunks_exact(12)
            .map(|p| {
                let f = |j: usize| {
                    let mut b = [0u8; 4];
                    b.copy_from_slice(&p[4 * j..4 * j + 4]);
                    f32::from_le_bytes(b)
                };
                [f(0), f(1), f(2)]
            })
            .collect();
        let colours = bytes[POINTS_HEADER_BYTES + 12 * n..]
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        Ok(Self {
            width,
            height,
            stride,
            k,
            positions,
            colours,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_refusals() {
        let cloud = PointCloud {
            width: 640,
            height: 480,
            stride: 3,
            k: [[500.0, 0.0, 320.5], [0.0, 501.0, 240.25], [0.0, 0.0, 1.0]],
            positions: vec![[0.5, -1.25, 3.0], [f32::MIN_POSITIVE, 2.0, 40.0]],
            colours: vec![[1, 2, 3], [250, 128, 0]],
        };
        let bytes = cloud.to_bytes().unwrap();
        assert_eq!(bytes.len(), POINTS_HEADER_BYTES + 2 * 15);
        assert_eq!(PointCloud::from_bytes(&bytes).unwrap(), cloud);
        assert_eq!(
            PointCloud::from_bytes(&bytes[..bytes.len() - 1]),
            Err(PointsError::Length {
                count: 2,
                expected: 126,
                got: 125
            })
        );
        let mut wrong = bytes.clone();
        wrong[0] = b'X';
        assert_eq!(PointCloud::from_bytes(&wrong), Err(PointsError::Magic));
        let mut lopsided = cloud;
        lopsided.colours.pop();
        assert!(matches!(
            lopsided.to_bytes(),
            Err(PointsError::Mismatch { .. })
        ));
    }
}
