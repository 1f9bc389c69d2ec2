//! `la3d.Client`: the typed service client (`la3d_api::Client`), synchronous. Answers are
//! the contract's types as Python values; bodies from Python are checked against the
//! contract field by field before anything is sent; API errors are `la3d.ApiError`.

use std::future::Future;
use std::path::PathBuf;
use std::time::Duration;

use la3d_api::client::{ClientTls, Labels};
use la3d_api::{ClientError, ReviewChangeBody, ReviewClaimBody, ReviewSubmitBody, SubmitDataset};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use serde::de::DeserializeOwned;

/// Raises the package's own exception classes (`la3d/_errors.py`, with their attributes).
fn raise(py: Python<'_>, e: ClientError) -> PyErr {
    let made = (|| -> PyResult<PyErr> {
        let errors = py.import("la3d._errors")?;
        let value = match &e {
            ClientError::Api { status, error } => errors.getattr("ApiError")?.call1((
                e.to_string(),
                *status,
                error.code.clone(),
                error.message.clone(),
                error.transient,
            ))?,
            ClientError::Unreachable(_) => {
                errors.getattr("Unreachable")?.call1((e.to_string(),))?
            }
            ClientError::Malformed { status, .. } => errors.getattr("ApiError")?.call1((
                e.to_string(),
                *status,
                "malformed_answer",
                e.to_string(),
                false,
            ))?,
            ClientError::Tls(_) | ClientError::Io(_) => {
                errors.getattr("Error")?.call1((e.to_string(),))?
            }
        };
        Ok(PyErr::from_value(value))
    })();
    made.unwrap_or_else(|err| err)
}

fn body<T: DeserializeOwned>(name: &str, obj: &Bound<'_, PyAny>) -> PyResult<T> {
    let value: serde_json::Value = pythonize::depythonize(obj)
        .map_err(|e| PyValueError::new_err(format!("{name}: not JSON-like: {e}")))?;
    serde_path_to_error::deserialize(value).map_err(|e| {
        let at = e.path().to_string();
        if at == "." {
            PyValueError::new_err(format!("{name}: {}", e.inner()))
        } else {
            PyValueError::new_err(format!("{name}.{at}: {}", e.inner()))
        }
    })
}

fn to_python<'py, T: serde::Serialize>(py: Python<'py>, value: &T) -> PyResult<Bound<'py, PyAny>> {
    // Through JSON's value, so that fixed-size arrays arrive as lists (serde's tuples
    // would be Python tuples), as json.load gives them.
    let value = serde_json::to_value(value).map_err(|e| PyValueError::new_err(e.to_string()))?;
    pythonize::pythonize(py, &value).map_err(|e| PyValueError::new_err(e.to_string()))
}

fn labels(value: &str) -> PyResult<Labels> {
    match value {
        "pseudo" => Ok(Labels::Pseudo),
        "refined" => Ok(Labels::Refined),
        "reviewed_only" => Ok(Labels::ReviewedOnly),
        other => Err(PyValueError::new_err(format!(
            "labels: {other:?} is not one of \"pseudo\", \"refined\", \"reviewed_only\""
        ))),
    }
}

#[pyclass(module = "la3d._la3d", frozen, subclass)]
pub struct Client {
    inner: la3d_api::Client,
    runtime: tokio::runtime::Runtime,
}

impl Client {
    /// Runs a call outside the GIL; Ctrl-C waits for the call's timeout.
    fn call<'py, T, F>(
        &self,
        py: Python<'py>,
        make: impl FnOnce(la3d_api::Client) -> F + Send,
    ) -> PyResult<T>
    where
        F: Future<Output = Result<T, ClientError>>,
        T: Send,
    {
        let inner = self.inner.clone();
        py.detach(|| self.runtime.block_on(make(inner)))
            .map_err(|e| raise(py, e))
    }

    fn answer<'py, T, F>(
        &self,
        py: Python<'py>,
        make: impl FnOnce(la3d_api::Client) -> F + Send,
    ) -> PyResult<Bound<'py, PyAny>>
    where
        F: Future<Output = Result<T, ClientError>>,
        T: Send + serde::Serialize,
    {
        let value = self.call(py, make)?;
        to_python(py, &value)
    }
}

#[pymethods]
impl Client {
    #[new]
    #[pyo3(signature = (url, token = None, *, timeout = 30.0, ca_cert = None, client_cert = None))]
    fn new(
        url: &str,
        token: Option<String>,
        timeout: f64,
        ca_cert: Option<PathBuf>,
        client_cert: Option<PathBuf>,
    ) -> PyResult<Self> {
        if !(timeout.is_finite() && timeout > 0.0 && timeout <= 86_400.0) {
            return Err(PyValueError::new_err(format!(
                "timeout: {timeout} s is not between 0 and a day"
            )));
        }
        if !(url.starts_with("http://") || url.starts_with("https://")) {
            return Err(PyValueError::new_err(format!(
                "url: {url:?} is not an http:// or https:// address"
            )));
        }
        let read = |name: &str, path: Option<PathBuf>| -> PyResult<Option<Vec<u8>>> {
            path.map(|p| {
                std::fs::read(&p).map_err(|e| {
                    PyValueError::new_err(format!("{name}: reading {}: {e}", p.display()))
                })
            })
            .transpose()
        };
        let tls = ClientTls {
            ca_pem: read("ca_cert", ca_cert)?,
            identity_pem: read("client_cert", client_cert)?,
        };
        let inner = la3d_api::Client::with_tls(url, token, Duration::from_secs_f64(timeout), &tls)
            .map_err(|e| PyValueError::new_err(e.to_string()))?
            .tagged("python");
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| PyRuntimeError::new_err(format!("starting the client's runtime: {e}")))?;
        Ok(Self { inner, runtime })
    }

    #[getter]
    fn url(&self) -> String {
        self.inner.base().to_string()
    }

    /// Submits a dataset (the API's `SubmitDataset` as a dict); the same name again
    /// returns the existing dataset.
    fn submit<'py>(
        &self,
        py: Python<'py>,
        dataset: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let dataset: SubmitDataset = body("dataset", dataset)?;
        self.answer(py, |c| async move { c.submit(&dataset).await })
    }

    fn datasets<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        self.answer(py, |c| async move { c.datasets().await })
    }

    fn progress<'py>(&self, py: Python<'py>, dataset: i64) -> PyResult<Bound<'py, PyAny>> {
        self.answer(py, |c| async move { c.progress(dataset).await })
    }

    fn failures<'py>(&self, py: Python<'py>, dataset: i64) -> PyResult<Bound<'py, PyAny>> {
        self.answer(py, |c| async move { c.failures(dataset).await })
    }

    fn skipped<'py>(&self, py: Python<'py>, dataset: i64) -> PyResult<Bound<'py, PyAny>> {
        self.answer(py, |c| async move { c.skipped(dataset).await })
    }

    #[pyo3(signature = (dataset, code = None))]
    fn retry_failed<'py>(
        &self,
        py: Python<'py>,
        dataset: i64,
        code: Option<String>,
    ) -> PyResult<Bound<'py, PyAny>> {
        self.answer(py, |c| async move {
            c.retry_failed(dataset, code.as_deref()).await
        })
    }

    fn cancel<'py>(&self, py: Python<'py>, dataset: i64) -> PyResult<Bound<'py, PyAny>> {
        self.answer(py, |c| async move { c.cancel(dataset).await })
    }

    fn resume<'py>(&self, py: Python<'py>, dataset: i64) -> PyResult<Bound<'py, PyAny>> {
        self.answer(py, |c| async move { c.resume(dataset).await })
    }

    /// Streams the dataset's COCO3D file into `path` as it arrives (never whole in
    /// memory); the bytes written. A failed export leaves no file behind.
    #[pyo3(signature = (dataset, path, labels = "pseudo"))]
    fn export(&self, py: Python<'_>, dataset: i64, path: PathBuf, labels: &str) -> PyResult<u64> {
        let which = self::labels(labels)?;
        let shown = path.display().to_string();
        let file = std::fs::File::create(&path)
            .map_err(|e| PyValueError::new_err(format!("path: creating {shown}: {e}")))?;
        let result = self.call(py, |c| async move {
            let mut out = std::io::BufWriter::new(file);
            let n = c.export_labels_into(dataset, which, &mut out).await?;
            std::io::Write::flush(&mut out)?;
            Ok(n)
        });
        if result.is_err() {
            let _ = std::fs::remove_file(&path);
        }
        result
    }

    fn open_review<'py>(&self, py: Python<'py>, dataset: i64) -> PyResult<Bound<'py, PyAny>> {
        self.answer(py, |c| async move { c.open_review(dataset).await })
    }

    /// Claims an image to review (`ReviewClaimBody`: annotator, order, image, reopen).
    fn claim_review<'py>(
        &self,
        py: Python<'py>,
        dataset: i64,
        claim: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let claim: ReviewClaimBody = body("claim", claim)?;
        self.answer(py, |c| async move { c.claim_review(dataset, &claim).await })
    }

    fn review_image<'py>(
        &self,
        py: Python<'py>,
        dataset: i64,
        image: i64,
    ) -> PyResult<Bound<'py, PyAny>> {
        self.answer(py, |c| async move { c.review_image(dataset, image).await })
    }

    /// One change to a held image (`ReviewChangeBody`: token, version, change).
    fn change_review<'py>(
        &self,
        py: Python<'py>,
        dataset: i64,
        image: i64,
        change: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let change: ReviewChangeBody = body("change", change)?;
        self.answer(py, |c| async move {
            c.change_review(dataset, image, &change).await
        })
    }

    /// Done with a held image (`ReviewSubmitBody`: token, version, time_ms).
    fn submit_review(
        &self,
        py: Python<'_>,
        dataset: i64,
        image: i64,
        submit: &Bound<'_, PyAny>,
    ) -> PyResult<()> {
        let submit: ReviewSubmitBody = body("submit", submit)?;
        self.call(py, |c| async move {
            c.submit_review(dataset, image, &submit).await
        })
    }

    fn review_report<'py>(&self, py: Python<'py>, dataset: i64) -> PyResult<Bound<'py, PyAny>> {
        self.answer(py, |c| async move { c.review_report(dataset).await })
    }

    fn workers<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        self.answer(py, |c| async move { c.workers().await })
    }
}
