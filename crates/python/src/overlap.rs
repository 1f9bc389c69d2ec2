//! `box3d_overlap`: PyTorch3D's signature and checks, la3d's exact float64 intersection.

use la3d_geometry::iou::{overlap_unchecked, validate, Validity, Which};
use la3d_geometry::Point3;
use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray2, PyReadonlyArray3};
use pyo3::exceptions::{PyMemoryError, PyValueError};
use pyo3::prelude::*;
use rayon::prelude::*;

/// An `(N, 8, 3)` array as boxes, or a `ValueError` naming the argument.
pub(crate) fn corner_sets(
    name: &str,
    array: &PyReadonlyArray3<'_, f64>,
) -> PyResult<Vec<[Point3<f64>; 8]>> {
    let view = array.as_array();
    let shape = view.shape();
    if shape.len() != 3 || shape[1] != 8 || shape[2] != 3 {
        return Err(PyValueError::new_err(format!(
            "{name}: expected corners of shape (N, 8, 3), got {shape:?}"
        )));
    }
    let mut out = Vec::with_capacity(shape[0]);
    for (i, b) in view.outer_iter().enumerate() {
        let corners: [Point3<f64>; 8] =
            std::array::from_fn(|k| Point3::new(b[[k, 0]], b[[k, 1]], b[[k, 2]]));
        if let Some(bad) = corners
            .iter()
            .position(|c| !c.iter().all(|v| v.is_finite()))
        {
            return Err(PyValueError::new_err(format!(
                "{name}[{i}]: corner {bad} is not finite ({:?})",
                [corners[bad].x, corners[bad].y, corners[bad].z]
            )));
        }
        out.push(corners);
    }
    Ok(out)
}

/// Two `(N, M)` arrays.
type Pair<'py> = (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<f64>>);

/// Intersection volumes and IoUs of every pair, `(N, M)` each. Both sets are checked as
/// PyTorch3D checks them (coplanar faces, triangles of non-zero area, within `eps`).
#[pyfunction]
#[pyo3(signature = (boxes1, boxes2, eps = 1e-4))]
pub fn box3d_overlap<'py>(
    py: Python<'py>,
    boxes1: PyReadonlyArray3<'py, f64>,
    boxes2: PyReadonlyArray3<'py, f64>,
    eps: f64,
) -> PyResult<Pair<'py>> {
    if !(eps.is_finite() && eps >= 0.0) {
        return Err(PyValueError::new_err(format!(
            "eps: must be finite and not negative, got {eps}"
        )));
    }
    let first = corner_sets("boxes1", &boxes1)?;
    let second = corner_sets("boxes2", &boxes2)?;
    let limits = Validity {
        coplanar_eps: eps,
        min_triangle_area: eps,
    };
    for (name, set, which) in [
        ("boxes1", &first, Which::First),
        ("boxes2", &second, Which::Second),
    ] {
        for (i, b) in set.iter().enumerate() {
            validate(b, limits, which).map_err(|e| {
                // The geometry's message names its own argument ("first box"); here the
                // caller's array and row are what it needs.
                let text = e.to_string();
                let text = text
                    .strip_prefix("first box: ")
                    .or_else(|| text.strip_prefix("second box: "))
                    .unwrap_or(&text);
                PyValueError::new_err(format!("{name}[{i}]: {text}"))
            })?;
        }
    }
    let (n, m) = (first.len(), second.len());
    // Reserved before any work, so that a result too large for memory is a MemoryError
    // rather than an abort of the interpreter half way.
    let memory = || PyMemoryError::new_err(format!("{n} x {m} pairs: no memory for the result"));
    let total = n.checked_mul(m).ok_or_else(memory)?;
    let mut volumes: Vec<f64> = Vec::new();
    let mut ious: Vec<f64> = Vec::new();
    volumes.try_reserve_exact(total).map_err(|_| memory())?;
    ious.try_reserve_exact(total).map_err(|_| memory())?;
    volumes.resize(total, 0.0);
    ious.resize(total, 0.0);
    let row = m.max(1);
    py.detach(|| {
        volumes
            .par_chunks_mut(row)
            .zip(ious.par_chunks_mut(row))
            .zip(first.par_iter())
            .for_each(|((v, iou), a)| {
                for (j, b) in second.iter().enumerate() {
                    let o = overlap_unchecked(a, b);
                    v[j] = o.intersection;
                    iou[j] = o.iou;
                }
            });
    });
    let shape = |values: Vec<f64>| {
        Array2::from_shape_vec((n, m), values)
            .map_err(|e| PyValueError::new_err(format!("result of shape ({n}, {m}): {e}")))
    };
    Ok((
        shape(volumes)?.into_pyarray(py),
        shape(ious)?.into_pyarray(py),
    ))
}
