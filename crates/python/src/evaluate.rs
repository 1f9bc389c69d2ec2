//! `evaluate` (the Omni3D protocol and LabelAny3D's relative metric, as `la3d eval`) and
//! COCO3D reading and writing. Files are read here, outside the GIL; what Python holds in
//! memory arrives as JSON bytes, named by the argument it came from.

use std::io::Write;
use std::path::PathBuf;

use la3d_eval::join::{disagreements, rejoin, unmatched, CategoryJoin, ImageJoin};
use la3d_eval::omni3d::{
    evaluate_3d, CategorySet, GroundTruthBox2d, IgnoreRules, Options, RELATIVE_SCALE_MAX,
};
use la3d_formats::coco3d::{
    parse_coco3d, parse_predictions, Coco3dFile, Omni3dPrediction, Predictions,
};
use pyo3::exceptions::{PyFileNotFoundError, PyOSError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyList};

/// A file by its path, JSON bytes by the argument's name, or Python values already read
/// into `T` (the fast path: no JSON between Python and Rust).
enum Source<T> {
    Path(PathBuf),
    Json { name: String, bytes: Vec<u8> },
    Parsed(T),
}

impl<T> Source<T> {
    /// Python values are read straight into `T`; where that fails they go through JSON
    /// (`la3d._json`, which names a non-finite number's place) and la3d-formats' parser,
    /// whose error names the record and the field. Both read by the same `Deserialize`.
    fn from_py(
        name: &str,
        obj: &Bound<'_, PyAny>,
        direct: impl Fn(&Bound<'_, PyAny>) -> Option<T>,
    ) -> PyResult<Self> {
        if let Ok(b) = obj.cast::<PyBytes>() {
            return Ok(Source::Json {
                name: name.to_string(),
                bytes: b.as_bytes().to_vec(),
            });
        }
        if let Ok(path) = obj.extract::<PathBuf>() {
            return Ok(Source::Path(path));
        }
        if let Some(parsed) = direct(obj) {
            return Ok(Source::Parsed(parsed));
        }
        let json = obj
            .py()
            .import("la3d")?
            .getattr("_json")?
            .call1((name, obj))?;
        let bytes = json.cast::<PyBytes>().map_err(|_| {
            PyValueError::new_err(format!(
                "{name}: expected a path, JSON bytes or JSON-like values"
            ))
        })?;
        Ok(Source::Json {
            name: name.to_string(),
            bytes: bytes.as_bytes().to_vec(),
        })
    }

    /// `T` itself, or the name errors give and the bytes to parse.
    fn read(self) -> PyResult<Result<T, (String, Vec<u8>)>> {
        match self {
            Source::Parsed(t) => Ok(Ok(t)),
            Source::Json { name, bytes } => Ok(Err((name, bytes))),
            Source::Path(path) => {
                let shown = path.display().to_string();
                std::fs::read(&path)
                    .map(|b| Err((shown.clone(), b)))
                    .map_err(|e| os_error(&format!("reading {shown}"), &e))
            }
        }
    }
}

/// Python floats may be NaN or infinite where JSON's may not: values holding one go the
/// JSON way, which refuses them naming where they are, as a file would be refused.
fn finite<'a>(values: impl IntoIterator<Item = &'a f64>) -> bool {
    values.into_iter().all(|v| v.is_finite())
}

fn file_is_finite(f: &Coco3dFile) -> bool {
    f.images.iter().all(|i| finite(i.k.iter().flatten()))
        && f.annotations.iter().all(|a| {
            finite(
                a.bbox2D_tight
                    .iter()
                    .chain(&a.bbox2D_proj)
                    .chain(&a.bbox2D_trunc)
                    .chain(a.bbox3D_cam.iter().flatten())
                    .chain(a.center_cam.iter().flatten())
                    .chain(a.dimensions.iter().flatten())
                    .chain(a.R_cam.iter().flatten().flatten())
                    .chain([&a.visibility, &a.truncation, &a.depth_error])
                    .chain(&a.score),
            )
        })
}

fn prediction_is_finite(p: &Omni3dPrediction) -> bool {
    finite(
        p.bbox
            .iter()
            .flatten()
            .chain(p.bbox3D.iter().flatten())
            .chain(p.center_cam.iter().flatten())
            .chain(p.dimensions.iter().flatten())
            .chain(p.pose.iter().flatten().flatten())
            .chain([&p.score])
            .chain(&p.depth),
    )
}

fn coco3d_values(obj: &Bound<'_, PyAny>) -> Option<Coco3dFile> {
    pythonize::depythonize(obj).ok().filter(file_is_finite)
}

fn prediction_values(obj: &Bound<'_, PyAny>) -> Option<Predictions> {
    if obj.is_instance_of::<PyList>() {
        pythonize::depythonize::<Vec<Omni3dPrediction>>(obj)
            .ok()
            .filter(|list| list.iter().all(prediction_is_finite))
            .map(Predictions::List)
    } else {
        coco3d_values(obj).map(Predictions::Coco3d)
    }
}

fn os_error(what: &str, e: &std::io::Error) -> PyErr {
    let text = format!("{what}: {e}");
    if e.kind() == std::io::ErrorKind::NotFound {
        PyFileNotFoundError::new_err(text)
    } else {
        PyOSError::new_err(text)
    }
}

fn to_python<'py, T: serde::Serialize + ?Sized>(
    py: Python<'py>,
    value: &T,
) -> PyResult<Bound<'py, PyAny>> {
    // Through JSON's value, so that fixed-size arrays arrive as lists (serde's tuples
    // would be Python tuples), as json.load gives them.
    let value = serde_json::to_value(value).map_err(|e| PyValueError::new_err(e.to_string()))?;
    pythonize::pythonize(py, &value).map_err(|e| PyValueError::new_err(e.to_string()))
}

fn choice<T: Copy>(name: &str, value: &str, choices: &[(&str, T)]) -> PyResult<T> {
    choices
        .iter()
        .find(|(k, _)| *k == value)
        .map(|(_, v)| *v)
        .ok_or_else(|| {
            let names: Vec<&str> = choices.iter().map(|(k, _)| *k).collect();
            PyValueError::new_err(format!("{name}: {value:?} is not one of {names:?}"))
        })
}

/// The report `la3d eval --json` writes (summary x100, per-category rows, the relative
/// metric's scales, counts), with `per_object` rows when asked.
#[pyfunction]
#[pyo3(signature = (
    gt, predictions, *, relative = false, relative_scale_step = 0.1, categories = "all",
    gt_box_2d = "truncated", match_images = "id", match_categories = "id", per_object = false
))]
#[allow(clippy::too_many_arguments)]
pub fn evaluate<'py>(
    py: Python<'py>,
    gt: &Bound<'py, PyAny>,
    predictions: &Bound<'py, PyAny>,
    relative: bool,
    relative_scale_step: f64,
    categories: &str,
    gt_box_2d: &str,
    match_images: &str,
    match_categories: &str,
    per_object: bool,
) -> PyResult<Bound<'py, PyAny>> {
    if !(0.001..=1.0).contains(&relative_scale_step) {
        return Err(PyValueError::new_err(format!(
            "relative_scale_step: {relative_scale_step} is not between 0.001 and 1 (the scan \
             covers step, 2 step, ... up to {RELATIVE_SCALE_MAX})"
        )));
    }
    let options = Options {
        categories: choice(
            "categories",
            categories,
            &[("all", CategorySet::All), ("coco3d", CategorySet::Coco3d)],
        )?,
        relative,
        relative_scale_step,
        rules: IgnoreRules {
            box_2d: choice(
                "gt_box_2d",
                gt_box_2d,
                &[
                    ("truncated", GroundTruthBox2d::Truncated),
                    ("projected", GroundTruthBox2d::Projected),
                ],
            )?,
            ..Default::default()
        },
    };
    let images = choice(
        "match_images",
        match_images,
        &[
            ("id", ImageJoin::Id),
            ("coco_image_id", ImageJoin::CocoImageId),
        ],
    )?;
    let joins = choice(
        "match_categories",
        match_categories,
        &[("id", CategoryJoin::Id), ("name", CategoryJoin::Name)],
    )?;
    let gt = Source::from_py("gt", gt, coco3d_values)?;
    let predictions = Source::from_py("predictions", predictions, prediction_values)?;
    let value = py.detach(move || -> PyResult<serde_json::Value> {
        let (gt_name, gt) = match gt.read()? {
            Ok(file) => ("gt".to_string(), file),
            Err((name, bytes)) => {
                let file = parse_coco3d(&name, &bytes)
                    .map_err(|e| PyValueError::new_err(e.to_string()))?;
                (name, file)
            }
        };
        let (pred_name, mut pred) = match predictions.read()? {
            Ok(pred) => ("predictions".to_string(), pred),
            Err((name, bytes)) => {
                let pred = parse_predictions(&name, &bytes)
                    .map_err(|e| PyValueError::new_err(e.to_string()))?;
                (name, pred)
            }
        };
        rejoin(&gt, &mut pred, images, joins)
            .map_err(|e| PyValueError::new_err(format!("{pred_name} against {gt_name}: {e}")))?;
        let missing = unmatched(&gt, &pred);
        let disagree = disagreements(&gt);
        let (report, objects) = evaluate_3d(&gt, &pred, &options);
        let json = |e: serde_json::Error| PyValueError::new_err(e.to_string());
        let mut value = serde_json::to_value(&report).map_err(json)?;
        value["unmatched_predictions"] = serde_json::to_value(missing).map_err(json)?;
        value["disagreements"] = serde_json::to_value(&disagree).map_err(json)?;
        if per_object {
            value["per_object"] = serde_json::to_value(&objects).map_err(json)?;
        }
        Ok(value)
    })?;
    to_python(py, &value)
}

/// A COCO3D file (path or JSON bytes), checked field by field as la3d reads it, as
/// Python values.
#[pyfunction]
#[pyo3(signature = (source, name = "data"))]
pub fn read_coco3d<'py>(
    py: Python<'py>,
    source: &Bound<'py, PyAny>,
    name: &str,
) -> PyResult<Bound<'py, PyAny>> {
    let source = Source::from_py(name, source, coco3d_values)?;
    let file = py.detach(move || match source.read()? {
        Ok(file) => Ok(file),
        Err((shown, bytes)) => {
            parse_coco3d(&shown, &bytes).map_err(|e| PyValueError::new_err(e.to_string()))
        }
    })?;
    to_python(py, &file)
}

/// Checks JSON bytes as a COCO3D file and writes it to `path`; the bytes written.
#[pyfunction]
#[pyo3(signature = (data, path, name = "data"))]
pub fn write_coco3d(
    py: Python<'_>,
    data: &Bound<'_, PyBytes>,
    path: PathBuf,
    name: &str,
) -> PyResult<u64> {
    let bytes = data.as_bytes().to_vec();
    let name = name.to_string();
    py.detach(move || {
        let file = parse_coco3d(&name, &bytes).map_err(|e| PyValueError::new_err(e.to_string()))?;
        let shown = path.display().to_string();
        let out =
            std::fs::File::create(&path).map_err(|e| os_error(&format!("creating {shown}"), &e))?;
        let mut w = std::io::BufWriter::new(out);
        serde_json::to_writer(&mut w, &file)
            .map_err(|e| PyValueError::new_err(format!("writing {shown}: {e}")))?;
        w.flush()
            .map_err(|e| os_error(&format!("writing {shown}"), &e))?;
        let written = w
            .get_ref()
            .metadata()
            .map_err(|e| os_error(&format!("writing {shown}"), &e))?
            .len();
        Ok(written)
    })
}
