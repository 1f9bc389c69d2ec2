//! A small server of the Open Inference Protocol (KServe v2 REST) for tests: each request
//! to `POST /v2/models/{model}[/versions/{v}]/infer` goes to a handler that decides the
//! answer, and calls are counted per model.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::post;
use axum::{Json, Router};
use base64::engine::general_purpose::STANDARD as BASE64;
use base64::Engine;
use serde_json::{json, Value};

/// What the server answers.
pub enum Answer {
    /// 200 with these output tensors.
    Outputs(Vec<Value>),
    /// An error status with `{"error": message}`.
    Status(u16, String),
    /// 200 with a body that is not the protocol's.
    Raw(String),
    /// The answer, after a wait.
    After(Duration, Box<Answer>),
}

pub type Handler = dyn Fn(&str, &Value) -> Answer + Send + Sync;

struct Shared {
    handler: Arc<Handler>,
    calls: Mutex<HashMap<String, usize>>,
}

pub struct KserveServer {
    /// `http://127.0.0.1:PORT`.
    pub url: String,
    shared: Arc<Shared>,
}

impl KserveServer {
    /// Requests so far for `model` (or `model/versions/V` for one version's route).
    pub fn calls(&self, model: &str) -> usize {
        self.shared
            .calls
            .lock()
            .map(|c| c.get(model).copied().unwrap_or(0))
            .unwrap_or(0)
    }
}

fn respond(
    answer: Answer,
) -> std::pin::Pin<Box<dyn std::future::Future<Output = Response> + Send>> {
    Box::pin(async move {
        match answer {
            Answer::Outputs(outputs) => {
                Json(json!({"model_name": "test", "outputs": outputs})).into_response()
            }
            Answer::Status(status, message) => (
                StatusCode::from_u16(status).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR),
                Json(json!({"error": message})),
            )
                .into_response(),
            Answer::Raw(body) => body.into_response(),
            Answer::After(wait, then) => {
                tokio::time::sleep(wait).await;
                respond(*then).await
            }
        }
    })
}

/// Counts the call under `model`, and a versioned one under `model/versions/V` too.
async fn infer(
    shared: Arc<Shared>,
    model: String,
    version: Option<String>,
    body: Value,
) -> Response {
    if let Ok(mut c) = shared.calls.lock() {
        *c.entry(model.clone()).or_default() += 1;
        if let Some(v) = version {
            *c.entry(format!("{model}/versions/{v}")).or_default() += 1;
        }
    }
    let answer = (shared.handler)(&model, &body);
    respond(answer).await
}

/// Starts the server on a random loopback port, in its own runtime thread (the models'
/// client is blocking, so tests call it from plain threads).
pub fn spawn_kserve(handler: Arc<Handler>) -> KserveServer {
    spawn_kserve_with(handler, None)
}

/// [`spawn_kserve`] over HTTPS with a certificate of [`crate::tls::TestCa`] (`cert`, `key`).
pub fn spawn_kserve_tls(
    handler: Arc<Handler>,
    cert: &std::path::Path,
    key: &std::path::Path,
) -> KserveServer {
    let config = crate::tls::server_config(cert, key);
    spawn_kserve_with(handler, Some(config))
}

fn spawn_kserve_with(
    handler: Arc<Handler>,
    tls: Option<Arc<rustls::ServerConfig>>,
) -> KserveServer {
    let scheme = if tls.is_some() { "https" } else { "http" };
    let shared = Arc::new(Shared {
        handler,
        calls: Mutex::new(HashMap::new()),
    });
    let state = shared.clone();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .expect("a tokio runtime for the test server");
        rt.block_on(async move {
            let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
                .await
                .expect("a loopback port");
            let _ = tx.send(listener.local_addr().expect("the bound address"));
            let app = Router::new()
                .route(
                    "/v2/models/{model}/infer",
                    post(
                        |State(s): State<Arc<Shared>>,
                         Path(model): Path<String>,
                         Json(body): Json<Value>| {
                            infer(s, model, None, body)
                        },
                    ),
                )
                .route(
                    "/v2/models/{model}/versions/{version}/infer",
                    post(
                        |State(s): State<Arc<Shared>>,
                         Path((model, version)): Path<(String, String)>,
                         Json(body): Json<Value>| {
                            infer(s, model, Some(version), body)
                        },
                    ),
                )
                .with_state(state);
            match tls {
                None => {
                    let _ = axum::serve(listener, app).await;
                }
                Some(config) => serve_tls(listener, app, config).await,
            }
        });
    });
    let addr = rx.recv().expect("the test server's address");
    KserveServer {
        url: format!("{scheme}://{addr}"),
        shared,
    }
}

async fn serve_tls(
    listener: tokio::net::TcpListener,
    app: Router,
    config: Arc<rustls::ServerConfig>,
) {
    let acceptor = tokio_rustls::TlsAcceptor::from(config);
    while let Ok((stream, _)) = listener.accept().await {
        let acceptor = acceptor.clone();
        let service = hyper_util::service::TowerToHyperService::new(app.clone());
        tokio::spawn(async move {
            // A client that refuses the certificate ends its handshake here.
            let Ok(stream) = acceptor.accept(stream).await else {
                return;
            };
            let _ = hyper::server::conn::http1::Builder::new()
                .serve_connection(hyper_util::rt::TokioIo::new(stream), service)
                .await;
        });
    }
}

/// The request's input tensor `name`.
pub fn input<'a>(body: &'a Value, name: &str) -> Option<&'a Value> {
    body["inputs"]
        .as_array()?
        .iter()
        .find(|i| i["name"] == name)
}

/// The image in the request's BYTES input `name` (base64 PNG).
pub fn image_input(body: &Value, name: &str) -> image::DynamicImage {
    let b64 = input(body, name)
        .and_then(|i| i["data"][0].as_str())
        .unwrap_or_default();
    let bytes = BASE64.decode(b64).unwrap_or_default();
    image::load_from_memory(&bytes).unwrap_or_else(|e| panic!("input `{name}`: {e}"))
}

/// A BYTES output of one element, base64.
pub fn bytes_output(name: &str, bytes: &[u8]) -> Value {
    json!({"name": name, "shape": [1], "datatype": "BYTES",
           "parameters": {"content_type": "base64"}, "data": [BASE64.encode(bytes)]})
}

/// An FP32 output; NaN becomes null (JSON has no NaN).
pub fn fp32_output(name: &str, shape: &[usize], data: &[f32]) -> Value {
    let data: Vec<Value> = data
        .iter()
        .map(|v| if v.is_finite() { json!(v) } else { Value::Null })
        .collect();
    json!({"name": name, "shape": shape, "datatype": "FP32", "data": data})
}

/// PNG bytes.
pub fn png_bytes(image: &image::DynamicImage) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    image
        .write_to(&mut out, image::ImageFormat::Png)
        .expect("PNG encoding in memory");
    out.into_inner()
}
