//! la3d for Python (`la3d._la3d`, wrapped by the `la3d` package in `python/`): the
//! Omni3D evaluator, PyTorch3D's `box3d_overlap` exactly, box and camera conversions on
//! NumPy arrays, COCO3D reading and writing, and the coordinator's client.
//!
//! Every function takes what Python hands it and answers a Python exception for bad
//! input (shapes, non-finite values, malformed files, API errors): nothing here may
//! panic, as a panic would surface as PyO3's `PanicException` instead of an error that
//! names the argument. Long computations and network waits release the GIL.

mod boxes;
mod client;
mod evaluate;
mod overlap;

use pyo3::prelude::*;

#[pymodule]
fn _la3d(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(overlap::box3d_overlap, m)?)?;
    m.add_function(wrap_pyfunction!(boxes::box_to_corners, m)?)?;
    m.add_function(wrap_pyfunction!(boxes::corners_to_box, m)?)?;
    m.add_function(wrap_pyfunction!(boxes::project, m)?)?;
    m.add_function(wrap_pyfunction!(boxes::unproject, m)?)?;
    m.add_function(wrap_pyfunction!(boxes::projected_boxes, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate::evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate::read_coco3d, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate::write_coco3d, m)?)?;
    m.add_class::<client::Client>()?;
    Ok(())
}
