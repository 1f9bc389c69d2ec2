//! The remote backend against a small server of the Open Inference Protocol (KServe v2
//! REST) started inside the test: every capability, retries, timeouts, and servers that
//! answer wrongly.

use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::post;
use axum::{Json, Router};
use base64::engine::general_purpose::STANDARD as BASE64;
use base64::Engine;
use la3d_geometry::mesh::{box_mesh, mesh_from_gltf, mesh_to_glb, no_external_resources};
use la3d_models::remote::{png, RemoteConfig, RemoteModel};
use la3d_models::{
    AmodalCompletionModel, ElevationModel, ImageTo3dModel, MatcherModel, MetricDepthModel,
    ModelError, RelativeGeometryModel, RgbImage, RgbaImage, SuperResolutionModel,
};
use serde_json::{json, Value};

#[derive(Default)]
struct Server {
    /// Requests per model name.
    calls: Mutex<HashMap<String, usize>>,
    prompts: Mutex<Vec<String>>,
    flaky_failures_left: AtomicUsize,
}

fn input<'a>(body: &'a Value, name: &str) -> Option<&'a Value> {
    body["inputs"]
        .as_array()?
        .iter()
        .find(|i| i["name"] == name)
}

fn image_input(body: &Value, name: &str) -> image::DynamicImage {
    let b64 = input(body, name)
        .and_then(|i| i["data"][0].as_str())
        .unwrap_or_default();
    image::load_from_memory(&BASE64.decode(b64).unwrap_or_default()).unwrap()
}

fn formula(p: &image::Rgb<u8>) -> f32 {
    0.5 + 2.0 * f32::from(p.0[0]) / 255.0 + f32::from(p.0[1]) / 255.0
}

fn depth_of(img: &RgbImage, factor: f32) -> Vec<Value> {
    img.pixels().map(|p| json!(formula(p) * factor)).collect()
}

fn bytes_output(name: &str, bytes: &[u8]) -> Value {
    json!({"name": name, "shape": [1], "datatype": "BYTES",
           "parameters": {"content_type": "base64"}, "data": [BASE64.encode(bytes)]})
}

fn answer(outputs: Vec<Value>) -> Response {
    Json(json!({"model_name": "m", "outputs": outputs})).into_response()
}

async fn infer(
    State(server): State<Arc<Server>>,
    Path(model): Path<String>,
    Json(body): Json<Value>,
) -> Response {
    *server
        .calls
        .lock()
        .unwrap()
        .entry(model.clone())
        .or_default() += 1;
    let depth_answer = |body: &Value, factor: f32| {
        let img = image_input(body, "image").to_rgb8();
        let (w, h) = img.dimensions();
        answer(vec![
            json!({"name": "depth", "shape": [1, h, w], "datatype": "FP32", "data": depth_of(&img, factor)}),
            json!({"name": "intrinsics", "shape": [3, 3], "datatype": "FP32",
                   "data": [[0.9, 0, 0.5], [0, 1.2, 0.5], [0, 0, 1]]}),
        ])
    };
    match model.as_str() {
        "relative" => depth_answer(&body, 1.0),
        "metric" => {
            let focal = input(&body, "focal_px")
                .and_then(|f| f["data"][0].as_f64())
                .unwrap_or(100.0);
            depth_answer(&body, focal as f32 / 100.0)
        }
        "flaky" => {
            let left = server.flaky_failures_left.load(Ordering::SeqCst);
            if left > 0 {
                server.flaky_failures_left.store(left - 1, Ordering::SeqCst);
                return (
                    StatusCode::SERVICE_UNAVAILABLE,
                    Json(json!({"error": "warming up"})),
                )
                    .into_response();
            }
            depth_answer(&body, 1.0)
        }
        "down" => (
            StatusCode::SERVICE_UNAVAILABLE,
            Json(json!({"error": "overloaded"})),
        )
            .into_response(),
        "slow" => {
            tokio::time::sleep(Duration::from_secs(3)).await;
            depth_answer(&body, 1.0)
        }
        "int_depth" => {
            let img = image_input(&body, "image").to_rgb8();
            let (w, h) = img.dimensions();
            answer(vec![
                json!({"name": "depth", "shape": [h, w], "datatype": "INT32",
                               "data": vec![1; (w * h) as usize]}),
            ])
        }
        "short_depth" => answer(vec![
            json!({"name": "depth", "shape": [2, 2], "datatype": "FP32",
                                            "data": [1.0, 1.0, 1.0, 1.0]}),
        ]),
        "lying_shape" => answer(vec![
            json!({"name": "depth", "shape": [4, 4], "datatype": "FP32",
                                            "data": [1.0, 1.0]}),
        ]),
        "no_depth" => answer(vec![
            json!({"name": "points", "shape": [1], "datatype": "FP32", "data": [1.0]}),
        ]),
        "garbage" => "<html>proxy error</html>".into_response(),
        "sr" => {
            let img = image_input(&body, "image").to_rgb8();
            let (w, h) = img.dimensions();
            let up = RgbImage::from_fn(w * 4, h * 4, |x, y| *img.get_pixel(x / 4, y / 4));
            answer(vec![bytes_output("image", &png(&up))])
        }
        "sr_x2" => {
            let img = image_input(&body, "image").to_rgb8();
            let up = RgbImage::new(img.width() * 2, img.height() * 2);
            answer(vec![bytes_output("image", &png(&up))])
        }
        "amodal" => {
            let prompt = input(&body, "prompt")
                .and_then(|p| p["data"][0].as_str())
                .unwrap_or_default();
            server.prompts.lock().unwrap().push(prompt.to_string());
            let mut crop = image_input(&body, "image").to_rgba8();
            crop.pixels_mut().for_each(|p| p.0[3] = 255);
            answer(vec![bytes_output("image", &png(&crop))])
        }
        "elevation" => answer(vec![
            json!({"name": "elevation_deg", "shape": [1], "datatype": "FP32", "data": [12.5]}),
        ]),
        "mesh" => {
            let glb = mesh_to_glb(&box_mesh(la3d_geometry::Vector3::new(0.5, 1.0, 0.25)));
            answer(vec![bytes_output("mesh", &glb)])
        }
        "matcher" => {
            let (q, r) = (image_input(&body, "query"), image_input(&body, "reference"));
            let data = [
                0.0,
                0.0,
                0.0,
                0.0,
                q.width() as f64,
                q.height() as f64,
                r.width() as f64,
                r.height() as f64,
            ];
            answer(vec![
                json!({"name": "matches", "shape": [2, 4], "datatype": "FP32", "data": data}),
            ])
        }
        _ => (
            StatusCode::NOT_FOUND,
            Json(json!({"error": format!("unknown model {model}")})),
        )
            .into_response(),
    }
}

/// The server on a random loopback port, in its own runtime thread.
fn spawn_server() -> (String, Arc<Server>) {
    let server = Arc::new(Server::default());
    let state = server.clone();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async move {
            let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
            tx.send(listener.local_addr().unwrap()).unwrap();
            let app = Router::new()
                .route("/v2/models/{model}/infer", post(infer))
                .route(
                    "/v2/models/{model}/versions/{version}/infer",
                    post(|s, Path((m, _v)): Path<(String, String)>, b| infer(s, Path(m), b)),
                )
                .with_state(state);
            axum::serve(listener, app).await.unwrap();
        });
    });
    let addr = rx.recv().unwrap();
    (format!("http://{addr}"), server)
}

fn model(url: &str, name: &str) -> RemoteModel {
    RemoteModel::new(RemoteConfig {
        url: url.to_string(),
        model: name.to_string(),
        version: None,
        timeout_s: 5.0,
        retries: 3,
        backoff_ms: 20,
        factor: 4,
    })
    .unwrap()
}

fn noise_image(w: u32, h: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([
            (x * 37 % 256) as u8,
            (y * 91 % 256) as u8,
            ((x + y) % 256) as u8,
        ])
    })
}

#[test]
fn every_capability_round_trips_through_the_protocol() {
    let (url, server) = spawn_server();
    let img = noise_image(13, 9);
    let rel = model(&url, "relative").relative_geometry(&img).unwrap();
    for (i, p) in img.pixels().enumerate() {
        assert!((rel.depth.values_m[i] - formula(p)).abs() < 1e-5);
    }
    assert_eq!(rel.k_normalised.unwrap()[1][1], 1.2f32 as f64);
    let met = model(&url, "metric")
        .metric_depth(&img, Some(250.0))
        .unwrap();
    assert!((met.depth.values_m[3] - formula(img.get_pixel(3, 0)) * 2.5).abs() < 1e-5);

    let up = model(&url, "sr").upscale(&img).unwrap();
    assert_eq!(up.dimensions(), (52, 36));
    assert_eq!(up.get_pixel(9, 5), img.get_pixel(2, 1));

    let crop = RgbaImage::from_fn(8, 8, |x, _| {
        image::Rgba([10, 20, 30, if x < 4 { 255 } else { 0 }])
    });
    let done = model(&url, "amodal")
        .complete(&crop, "dining table")
        .unwrap();
    assert!(done.pixels().all(|p| p.0 == [10, 20, 30, 255]));
    assert_eq!(
        *server.prompts.lock().unwrap(),
        vec!["dining table".to_string()]
    );

    assert_eq!(model(&url, "elevation").elevation_deg(&crop).unwrap(), 12.5);
    let glb = model(&url, "mesh").mesh_glb(&crop).unwrap();
    let mesh = mesh_from_gltf(&glb, &no_external_resources).unwrap();
    let (lo, hi) = mesh.bounds().unwrap();
    assert!(((hi - lo) - la3d_geometry::Vector3::new(1.0, 2.0, 0.5)).norm() < 1e-6);

    let reference = noise_image(20, 30);
    let m = model(&url, "matcher").matches(&img, &reference).unwrap();
    assert_eq!(m.len(), 2);
    assert_eq!(
        (m[1].query_px, m[1].reference_px),
        ([13.0, 9.0], [20.0, 30.0])
    );

    let versioned = RemoteConfig {
        version: Some("3".into()),
        retries: 0,
        ..RemoteConfig {
            url: url.clone(),
            model: "relative".into(),
            version: None,
            timeout_s: 5.0,
            retries: 0,
            backoff_ms: 1,
            factor: 4,
        }
    };
    assert!(RemoteModel::new(versioned)
        .unwrap()
        .relative_geometry(&img)
        .is_ok());
}

#[test]
fn an_overloaded_server_is_retried_with_backoff_and_a_dead_one_is_reported_as_transient() {
    let (url, server) = spawn_server();
    let img = noise_image(4, 4);
    server.flaky_failures_left.store(2, Ordering::SeqCst);
    assert!(model(&url, "flaky").relative_geometry(&img).is_ok());
    assert_eq!(server.calls.lock().unwrap()["flaky"], 3);

    let err = model(&url, "down").relative_geometry(&img).unwrap_err();
    assert!(
        matches!(err, ModelError::Server { status: 503, .. }),
        "{err}"
    );
    assert!(
        err.is_transient() && err.to_string().contains("overloaded"),
        "{err}"
    );
    assert_eq!(
        server.calls.lock().unwrap()["down"],
        4,
        "the first attempt and 3 retries"
    );

    // A 404 is the same next time: no retry, not transient.
    let err = model(&url, "nonexistent")
        .relative_geometry(&img)
        .unwrap_err();
    assert!(
        matches!(err, ModelError::Server { status: 404, .. }) && !err.is_transient(),
        "{err}"
    );
    assert_eq!(server.calls.lock().unwrap()["nonexistent"], 1);

    // Nobody listening.
    let closed = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        format!("http://{}", l.local_addr().unwrap())
    };
    let err = model(&closed, "relative")
        .relative_geometry(&img)
        .unwrap_err();
    assert!(
        matches!(err, ModelError::Unreachable { attempts: 4, .. }) && err.is_transient(),
        "{err}"
    );
}

#[test]
fn a_slow_server_times_out() {
    let (url, _server) = spawn_server();
    let slow = RemoteModel::new(RemoteConfig {
        url,
        model: "slow".into(),
        version: None,
        timeout_s: 0.3,
        retries: 1,
        backoff_ms: 10,
        factor: 4,
    })
    .unwrap();
    let started = std::time::Instant::now();
    let err = slow.relative_geometry(&noise_image(4, 4)).unwrap_err();
    assert!(
        matches!(err, ModelError::Unreachable { attempts: 2, .. }),
        "{err}"
    );
    assert!(
        err.to_string().to_lowercase().contains("timeout") || err.to_string().contains("timed out"),
        "{err}"
    );
    assert!(
        started.elapsed() < Duration::from_secs(2),
        "{:?}",
        started.elapsed()
    );
}

#[test]
fn wrong_answers_are_named_by_output_and_field() {
    let (url, _server) = spawn_server();
    let img = noise_image(6, 5);
    let cases = [
        ("int_depth", "datatype INT32"),
        ("short_depth", "expected [5, 6]"),
        ("lying_shape", "2 values for shape [4, 4]"),
        ("no_depth", "no output `depth`"),
        ("garbage", "not JSON"),
    ];
    for (name, expected) in cases {
        let err = model(&url, name).relative_geometry(&img).unwrap_err();
        let text = err.to_string();
        assert!(
            matches!(err, ModelError::BadResponse { .. }),
            "{name}: {text}"
        );
        assert!(
            text.contains(expected) && text.contains(name),
            "{name}: {text}"
        );
    }
    let err = model(&url, "sr_x2").upscale(&img).unwrap_err().to_string();
    assert!(err.contains("12x10") && err.contains("24x20"), "{err}");
}
