//! NumPy `.npy` files (format 1.0 / 2.0): little-endian f32 and f64 arrays, C or Fortran
//! order, parsed and checked rather than guessed.

use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum NpyError {
    #[error("not an .npy file (bad magic)")]
    Magic,
    #[error("unsupported .npy version {0}.{1}")]
    Version(u8, u8),
    #[error("truncated .npy file: {0}")]
    Truncated(&'static str),
    #[error("malformed .npy header: {0}")]
    Header(String),
    #[error("unsupported dtype '{0}' (expected little-endian <f4 or <f8)")]
    Dtype(String),
    #[error("data holds {got} bytes but shape {shape:?} of {item} bytes needs {expected}")]
    Size {
        shape: Vec<usize>,
        item: usize,
        expected: usize,
        got: usize,
    },
}

/// An array read from `.npy`, converted to f64 in C (row-major) order.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    pub shape: Vec<usize>,
    pub data: Vec<f64>,
}

fn header_value<'a>(header: &'a str, key: &str) -> Result<&'a str, NpyError> {
    let at = header
        .find(&format!("'{key}'"))
        .ok_or_else(|| NpyError::Header(format!("no '{key}' in {header}")))?;
    let rest = &header[at + key.len() + 2..];
    let colon = rest
        .find(':')
        .ok_or_else(|| NpyError::Header(format!("no value for '{key}'")))?;
    Ok(rest[colon + 1..].trim_start())
}

pub fn read_npy(bytes: &[u8]) -> Result<NpyArray, NpyError> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(NpyError::Magic);
    }
    let (major, minor) = (bytes[6], bytes[7]);
    let (header_len, start) = match major {
        1 => (usize::from(u16::from_le_bytes([bytes[8], bytes[9]])), 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(NpyError::Truncated("header length"));
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        _ => return Err(NpyError::Version(major, minor)),
    };
    let header = bytes
        .get(start..start + header_len)
        .ok_or(NpyError::Truncated("header"))?;
    let header = std::str::from_utf8(header).map_err(|e| NpyError::Header(e.to_string()))?;
    let descr = header_value(header, "descr")?;
    let descr = descr
        .trim_start_matches(['\'', '"'])
        .split(['\'', '"'])
        .next()
        .unwrap_or("");
    let item = match descr {
        "<f4" => 4,
        "<f8" => 8,
        other => return Err(NpyError::Dtype(other.to_string())),
    };
    let fortran = header_value(header, "fortran_order")?.starts_with("True");
    let shape_text = header_value(header, "shape")?;
    let inner = shape_text
        .strip_prefix('(')
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| NpyError::Header(format!("bad shape in {header}")))?;
    let shape: Vec<usize> = inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse()
                .map_err(|_| NpyError::Header(format!("bad dimension '{s}'")))
        })
        .collect::<Result<_, _>>()?;
    // The sizes come from the file: a product that does not fit is an error, not a wrap.
    let Some((count, expected)) = shape
        .iter()
        .try_fold(1usize, |n, d| n.checked_mul(*d))
        .and_then(|n| Some((n, n.checked_mul(item)?)))
    else {
        return Err(NpyError::Header(format!(
            "shape {shape:?} holds more elements than can be addressed"
        )));
    };
    let data = &bytes[start + header_len..];
    if data.len() != expected {
        return Err(NpyError::Size {
            shape,
            item,
            expected,
            got: data.len(),
        });
    }
    let values: Vec<f64> = if item == 4 {
        data.chunks_exact(4)
            .map(|c| f64::from(f32::from_le_bytes([c[0], c[1], c[2], c[3]])))
            .collect()
    } else {
        data.chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
            .collect()
    };
    let data = if fortran && shape.len() > 1 {
        // Column-major to row-major.
        let mut out = vec![0.0; count];
        let strides_f: Vec<usize> = shape
            .iter()
            .scan(1, |s, &d| {
                let v = *s;
                *s *= d;
                Some(v)
            })
            .collect();
        for (c_index, slot) in out.iter_mut().enumerate() {
            let mut rem = c_index;
            let mut f_index = 0;
            for (axis, &d) in shape.iter().enumerate().rev() {
                f_index += (rem % d) * strides_f[axis];
                rem /= d;
            }
            *slot = values[f_index];
        }
        out
    } else {
        values
    };
    Ok(NpyArray { shape, data })
}

fn header(descr: &str, shape: &[usize]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(usize::to_string).collect();
    let shape_text = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut h = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_text}, }}");
    // Pad so that the data starts on a 64-byte boundary, as numpy does.
    while (10 + h.len() + 1) % 64 != 0 {
        h.push(' ');
    }
    h.push('\n');
    let mut out = Vec::with_capacity(10 + h.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(h.len() as u16).to_le_bytes());
    out.extend_from_slice(h.as_bytes());
    out
}

/// A C-order little-endian f32 array.
pub fn write_npy_f32(shape: &[usize], data: &[f32]) -> Vec<u8> {
    let mut out = header("<f4", shape);
    out.reserve(data.len() * 4);
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// A C-order little-endian f64 array.
pub fn write_npy_f64(shape: &[usize], data: &[f64]) -> Vec<u8> {
    let mut out = header("<f8", shape);
    out.reserve(data.len() * 8);
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

#[cfg(test)]
mod tests {
    /// A shape whose product wraps around (2^63 + 1 rows of 2 is 2 modulo 2^64) with the
    /// bytes of the wrapped size, in Fortran order: an error, where it indexed out of
    /// bounds and panicked.
    #[test]
    fn a_shape_that_overflows_is_an_error_not_a_panic() {
        let header = "{'descr': '<f4', 'fortran_order': True, 'shape': (9223372036854775809, 2), }";
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
        bytes.extend_from_slice(header.as_bytes());
        bytes.extend_from_slice(&[0u8; 8]);
        let err = super::read_npy(&bytes).unwrap_err().to_string();
        assert!(err.contains("more elements than can be addressed"), "{err}");
    }

    use super::*;

    /// Replaces a same-length byte string inside the header.
    fn replace_in_header(bytes: &[u8], from: &[u8], to: &[u8]) -> Vec<u8> {
        let mut out = bytes.to_vec();
        let at = out[..128]
            .windows(from.len())
            .position(|w| w == from)
            .unwrap();
        out[at..at + to.len()].copy_from_slice(to);
        out
    }

    #[test]
    fn round_trip_f32_and_f64() {
        let a = read_npy(&write_npy_f32(
            &[2, 3],
            &[1.0, 2.0, 3.0, 4.0, 5.0, f32::NAN],
        ))
        .unwrap();
        assert_eq!(a.shape, vec![2, 3]);
        assert_eq!(&a.data[..5], &[1.0, 2.0, 3.0, 4.0, 5.0]);
        assert!(a.data[5].is_nan());
        let b = read_npy(&write_npy_f64(&[4], &[0.5, 1.5, 2.5, 3.5])).unwrap();
        assert_eq!((b.shape, b.data), (vec![4], vec![0.5, 1.5, 2.5, 3.5]));
    }

    #[test]
    fn fortran_order_is_reordered() {
        // numpy.asfortranarray([[1, 2, 3], [4, 5, 6]]) stores 1 4 2 5 3 6.
        let bytes = write_npy_f64(&[2, 3], &[1.0, 4.0, 2.0, 5.0, 3.0, 6.0]);
        let a = read_npy(&replace_in_header(&bytes, b"False", b"True ")).unwrap();
        assert_eq!(a.data, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    }

    #[test]
    fn bad_files_are_refused() {
        assert_eq!(read_npy(b"not numpy at all"), Err(NpyError::Magic));
        let good = write_npy_f32(&[2, 2], &[1.0; 4]);
        assert!(matches!(
            read_npy(&good[..good.len() - 1]),
            Err(NpyError::Size { .. })
        ));
        let int = replace_in_header(&good, b"<f4", b"<i4");
        assert_eq!(read_npy(&int), Err(NpyError::Dtype("<i4".into())));
    }
}
