//! Box conversions (Omni3D's conventions: `center_cam`, `dimensions` as `[w, h, l]`,
//! `R_cam` taking object axes to the camera's, corners in Omni3D / PyTorch3D order) and
//! pinhole cameras on NumPy arrays.

use la3d_formats::coco3d::{clip_to_image, projected_bbox};
use la3d_geometry::{Box3D, PinholeCamera, Point2, Point3};
use numpy::ndarray::{Array2, Array3};
use numpy::{
    IntoPyArray, PyArray2, PyArray3, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::overlap::corner_sets;

fn shape_error(name: &str, want: &str, got: &[usize]) -> PyErr {
    PyValueError::new_err(format!("{name}: expected shape {want}, got {got:?}"))
}

fn rows3(name: &str, a: &PyReadonlyArray2<'_, f64>) -> PyResult<Vec<[f64; 3]>> {
    let v = a.as_array();
    if v.shape()[1] != 3 {
        return Err(shape_error(name, "(N, 3)", v.shape()));
    }
    Ok(v.outer_iter().map(|r| [r[0], r[1], r[2]]).collect())
}

fn to_array3(rows: &[[[f64; 3]; 8]]) -> PyResult<Array3<f64>> {
    let flat: Vec<f64> = rows.iter().flatten().flatten().copied().collect();
    Array3::from_shape_vec((rows.len(), 8, 3), flat)
        .map_err(|e| PyValueError::new_err(e.to_string()))
}

fn to_array2<const K: usize>(rows: &[[f64; K]]) -> PyResult<Array2<f64>> {
    let flat: Vec<f64> = rows.iter().flatten().copied().collect();
    Array2::from_shape_vec((rows.len(), K), flat).map_err(|e| PyValueError::new_err(e.to_string()))
}

/// Corners `(N, 8, 3)` of boxes given by centres `(N, 3)`, dimensions `(N, 3)` and
/// rotations `(N, 3, 3)`; a rotation off by more than `tolerance` is refused.
#[pyfunction]
#[pyo3(signature = (center, dimensions, rotation, tolerance = 1e-6))]
pub fn box_to_corners<'py>(
    py: Python<'py>,
    center: PyReadonlyArray2<'py, f64>,
    dimensions: PyReadonlyArray2<'py, f64>,
    rotation: PyReadonlyArray3<'py, f64>,
    tolerance: f64,
) -> PyResult<Bound<'py, PyArray3<f64>>> {
    let centers = rows3("center", &center)?;
    let dims = rows3("dimensions", &dimensions)?;
    let r = rotation.as_array();
    if r.shape()[1] != 3 || r.shape()[2] != 3 {
        return Err(shape_error("rotation", "(N, 3, 3)", r.shape()));
    }
    if dims.len() != centers.len() || r.shape()[0] != centers.len() {
        return Err(PyValueError::new_err(format!(
            "center, dimensions and rotation hold {}, {} and {} boxes",
            centers.len(),
            dims.len(),
            r.shape()[0]
        )));
    }
    let mut out = Vec::with_capacity(centers.len());
    for (i, (c, d)) in centers.iter().zip(&dims).enumerate() {
        let rows = [0, 1, 2].map(|a| [r[[i, a, 0]], r[[i, a, 1]], r[[i, a, 2]]]);
        let b = Box3D::from_omni3d(*c, *d, rows, tolerance)
            .map_err(|e| PyValueError::new_err(format!("box {i}: {e}")))?;
        out.push(b.corners().map(|p| [p.x, p.y, p.z]));
    }
    Ok(to_array3(&out)?.into_pyarray(py))
}

/// Centres `(N, 3)`, dimensions `(N, 3)` and rotations `(N, 3, 3)` of boxes given by
/// corners `(N, 8, 3)`; corners that are not a box within `tolerance` metres are refused.
#[pyfunction]
#[pyo3(signature = (corners, tolerance = 1e-3))]
#[allow(clippy::type_complexity)]
pub fn corners_to_box<'py>(
    py: Python<'py>,
    corners: PyReadonlyArray3<'py, f64>,
    tolerance: f64,
) -> PyResult<(
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray3<f64>>,
)> {
    let sets = corner_sets("corners", &corners)?;
    let (mut centers, mut dims, mut rotations) = (Vec::new(), Vec::new(), Vec::new());
    for (i, c) in sets.iter().enumerate() {
        let b = Box3D::from_corners(c, tolerance)
            .map_err(|e| PyValueError::new_err(format!("corners[{i}]: {e}")))?;
        centers.push([b.center_in_cam.x, b.center_in_cam.y, b.center_in_cam.z]);
        dims.push(b.dimensions_whl_m);
        rotations.push(b.r_cam_rows());
    }
    let flat: Vec<f64> = rotations.iter().flatten().flatten().copied().collect();
    let r = Array3::from_shape_vec((rotations.len(), 3, 3), flat)
        .map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok((
        to_array2(&centers)?.into_pyarray(py),
        to_array2(&dims)?.into_pyarray(py),
        r.into_pyarray(py),
    ))
}

/// A camera from `K`; the size matters only where boxes are clipped to the image.
fn camera(k: &PyReadonlyArray2<'_, f64>, width: u32, height: u32) -> PyResult<PinholeCamera> {
    let v = k.as_array();
    if v.shape() != [3, 3] {
        return Err(shape_error("K", "(3, 3)", v.shape()));
    }
    let rows = [0, 1, 2].map(|i| [v[[i, 0]], v[[i, 1]], v[[i, 2]]]);
    PinholeCamera::from_k(rows, width.max(1), height.max(1))
        .map_err(|e| PyValueError::new_err(format!("K: {e}")))
}

/// Pixels `(N, 2)` of camera-frame points `(N, 3)`; NaN for a point not in front of the
/// camera.
#[pyfunction]
pub fn project<'py>(
    py: Python<'py>,
    k: PyReadonlyArray2<'py, f64>,
    points: PyReadonlyArray2<'py, f64>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let cam = camera(&k, 1, 1)?;
    let pts = rows3("points", &points)?;
    let out: Vec<[f64; 2]> = pts
        .iter()
        .map(|p| {
            cam.project(&Point3::new(p[0], p[1], p[2]))
                .map_or([f64::NAN; 2], |q| [q.x, q.y])
        })
        .collect();
    Ok(to_array2(&out)?.into_pyarray(py))
}

/// Camera-frame points `(N, 3)` at pixels `(N, 2)` and z-depths `(N,)` (metres).
#[pyfunction]
pub fn unproject<'py>(
    py: Python<'py>,
    k: PyReadonlyArray2<'py, f64>,
    pixels: PyReadonlyArray2<'py, f64>,
    depth: PyReadonlyArray1<'py, f64>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let cam = camera(&k, 1, 1)?;
    let px = pixels.as_array();
    if px.shape()[1] != 2 {
        return Err(shape_error("pixels", "(N, 2)", px.shape()));
    }
    let z = depth.as_array();
    if z.len() != px.shape()[0] {
        return Err(PyValueError::new_err(format!(
            "pixels and depth hold {} and {} values",
            px.shape()[0],
            z.len()
        )));
    }
    let out: Vec<[f64; 3]> = px
        .outer_iter()
        .zip(z.iter())
        .map(|(p, &d)| {
            let q = cam.unproject(&Point2::new(p[0], p[1]), d);
            [q.x, q.y, q.z]
        })
        .collect();
    Ok(to_array2(&out)?.into_pyarray(py))
}

/// XYXY boxes `(N, 4)` of projected corners `(N, 8, 3)`, as Omni3D's `bbox2D_proj`; with
/// `image_size = (width, height)`, cut to the image as its `bbox2D_trunc`. NaN where a
/// corner is behind the camera, or (cut) nothing is left in the image.
#[pyfunction]
#[pyo3(signature = (k, corners, image_size = None))]
pub fn projected_boxes<'py>(
    py: Python<'py>,
    k: PyReadonlyArray2<'py, f64>,
    corners: PyReadonlyArray3<'py, f64>,
    image_size: Option<(u32, u32)>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    if image_size.is_some_and(|(w, h)| w == 0 || h == 0) {
        return Err(PyValueError::new_err(format!(
            "image_size: width and height must be positive, got {image_size:?}"
        )));
    }
    let (w, h) = image_size.unwrap_or((1, 1));
    let cam = camera(&k, w, h)?;
    let sets = corner_sets("corners", &corners)?;
    let out: Vec<[f64; 4]> = sets
        .iter()
        .map(|c| {
            let b = projected_bbox(&cam, c);
            let b = match image_size {
                Some((w, h)) => b.and_then(|b| clip_to_image(b, w, h)),
                None => b,
            };
            b.unwrap_or([f64::NAN; 4])
        })
        .collect();
    Ok(to_array2(&out)?.into_pyarray(py))
}
