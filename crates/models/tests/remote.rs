//! The remote backend against a small server of the Open Inference Protocol (KServe v2
//! REST) started inside the test: every capability, retries, timeouts, and servers that
//! answer wrongly.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use la3d_geometry::mesh::{box_mesh, mesh_from_gltf, mesh_to_glb, no_external_resources};
use la3d_models::remote::{png, RemoteConfig, RemoteModel};
use la3d_models::{
    AmodalCompletionModel, DetectionModel, ElevationModel, ImageTo3dModel, MatcherModel,
    MetricDepthModel, ModelError, RelativeGeometryModel, RgbImage, RgbaImage, SegmentationModel,
    SuperResolutionModel,
};
use la3d_testkit::kserve::{
    bytes_output, fp32_output, image_input, input, spawn_kserve, Answer, KserveServer,
};
use serde_json::{json, Value};

fn formula(p: &image::Rgb<u8>) -> f32 {
    0.5 + 2.0 * f32::from(p.0[0]) / 255.0 + f32::from(p.0[1]) / 255.0
}

/// What the test server remembers between requests.
#[derive(Default)]
struct Memory {
    prompts: Mutex<Vec<String>>,
    flaky_failures_left: AtomicUsize,
}

fn depth_answer(body: &Value, factor: f32) -> Answer {
    let img = image_input(body, "image").to_rgb8();
    let (w, h) = img.dimensions();
    let depth: Vec<f32> = img.pixels().map(|p| formula(p) * factor).collect();
    Answer::Outputs(vec![
        fp32_output("depth", &[1, h as usize, w as usize], &depth),
        json!({"name": "intrinsics", "shape": [3, 3], "datatype": "FP32",
               "data": [[0.9, 0, 0.5], [0, 1.2, 0.5], [0, 0, 1]]}),
    ])
}

fn answer(memory: &Memory, model: &str, body: &Value) -> Answer {
    let one = |v: Value| Answer::Outputs(vec![v]);
    match model {
        "relative" => depth_answer(body, 1.0),
        "metric" => {
            let focal = input(body, "focal_px")
                .and_then(|f| f["data"][0].as_f64())
                .unwrap_or(100.0);
            depth_answer(body, focal as f32 / 100.0)
        }
        "flaky" => {
            let left = memory.flaky_failures_left.load(Ordering::SeqCst);
            if left > 0 {
                memory.flaky_failures_left.store(left - 1, Ordering::SeqCst);
                return Answer::Status(503, "warming up".into());
            }
            depth_answer(body, 1.0)
        }
        "down" => Answer::Status(503, "overloaded".into()),
        "gateway" => Answer::Status(502, "bad gateway".into()),
        "broken" => Answer::Status(500, "model raised ValueError".into()),
        "versioned" => Answer::Status(501, "Model versioning not supported yet".into()),
        "slow" => Answer::After(Duration::from_secs(3), Box::new(depth_answer(body, 1.0))),
        "int_depth" => {
            let img = image_input(body, "image").to_rgb8();
            let (w, h) = img.dimensions();
            one(
                json!({"name": "depth", "shape": [h, w], "datatype": "INT32",
                       "data": vec![1; (w * h) as usize]}),
            )
        }
        "short_depth" => one(fp32_output("depth", &[2, 2], &[1.0; 4])),
        "lying_shape" => one(json!({"name": "depth", "shape": [4, 4], "datatype": "FP32",
                                    "data": [1.0, 1.0]})),
        "no_depth" => one(fp32_output("points", &[1], &[1.0])),
        "garbage" => Answer::Raw("<html>proxy error</html>".into()),
        "sr" => {
            let img = image_input(body, "image").to_rgb8();
            let (w, h) = img.dimensions();
            let up = RgbImage::from_fn(w * 4, h * 4, |x, y| *img.get_pixel(x / 4, y / 4));
            one(bytes_output("image", &png(&up)))
        }
        "sr_x2" => {
            let img = image_input(body, "image").to_rgb8();
            one(bytes_output(
                "image",
                &png(&RgbImage::new(img.width() * 2, img.height() * 2)),
            ))
        }
        "amodal" => {
            let prompt = input(body, "prompt")
                .and_then(|p| p["data"][0].as_str())
                .unwrap_or_default();
            memory.prompts.lock().unwrap().push(prompt.to_string());
            let mut crop = image_input(body, "image").to_rgba8();
            crop.pixels_mut().for_each(|p| p.0[3] = 255);
            one(bytes_output("image", &png(&crop)))
        }
        "elevation" => one(fp32_output("elevation_deg", &[1], &[12.5])),
        "mesh" => {
            let glb = mesh_to_glb(&box_mesh(la3d_geometry::Vector3::new(0.5, 1.0, 0.25)));
            one(bytes_output("mesh", &glb))
        }
        "matcher" => {
            let (q, r) = (image_input(body, "query"), image_input(body, "reference"));
            let data = [
                0.0,
                0.0,
                0.0,
                0.0,
                q.width() as f32,
                q.height() as f32,
                r.width() as f32,
                r.height() as f32,
            ];
            one(fp32_output("matches", &[2, 4], &data))
        }
        "segment_bool" | "segment_logits" | "segment_short" => {
            let img = image_input(body, "image").to_rgb8();
            let (w, h) = (img.width() as usize, img.height() as usize);
            let boxes: Vec<f64> = input(body, "boxes")
                .and_then(|b| b["data"].as_array())
                .map(|d| d.iter().filter_map(Value::as_f64).collect())
                .unwrap_or_default();
            // Inside: the pixel centres within the box.
            let inside = |b: &[f64], x: usize, y: usize| {
                let (x, y) = (x as f64, y as f64);
                x >= b[0] && x <= b[2] && y >= b[1] && y <= b[3]
            };
            let n = boxes.len() / 4;
            let cells = |b: &[f64]| -> Vec<bool> {
                (0..h)
                    .flat_map(|y| (0..w).map(move |x| (x, y)))
                    .map(|(x, y)| inside(b, x, y))
                    .collect()
            };
            match model {
                "segment_bool" => one(
                    json!({"name": "masks", "shape": [n, h, w], "datatype": "BOOL",
                    "data": boxes.chunks(4).flat_map(cells).collect::<Vec<bool>>()}),
                ),
                "segment_logits" => Answer::Outputs(vec![
                    fp32_output(
                        "masks",
                        &[n, 1, h, w],
                        &boxes
                            .chunks(4)
                            .flat_map(cells)
                            .map(|i| if i { 3.5 } else { -2.0 })
                            .collect::<Vec<f32>>(),
                    ),
                    fp32_output(
                        "scores",
                        &[n],
                        &(0..n).map(|i| 0.5 + i as f32 / 10.0).collect::<Vec<f32>>(),
                    ),
                ]),
                _ => one(fp32_output(
                    "masks",
                    &[n, h, w - 1],
                    &vec![0.0; n * h * (w - 1)],
                )),
            }
        }
        "detect" | "detect_int" | "detect_bad_label" | "detect_flipped" => {
            let names: Vec<String> = input(body, "categories")
                .and_then(|c| c["data"].as_array())
                .map(|d| {
                    d.iter()
                        .filter_map(|v| v.as_str().map(String::from))
                        .collect()
                })
                .unwrap_or_default();
            memory.prompts.lock().unwrap().extend(names.iter().cloned());
            // One box per name, the last reaching past the image's right edge (as a detector
            // that pads to a square answers), and one that is only a line.
            let n = names.len();
            let mut boxes = Vec::new();
            for i in 0..n {
                let x = 2.0 * i as f32;
                boxes.extend([x, 1.0, x + 3.0, 4.0]);
            }
            boxes.extend([5.0, 2.0, 40.0, 6.0, 1.0, 1.0, 1.0, 3.0]);
            if model == "detect_flipped" {
                boxes[2] = -1.0;
            }
            let labels: Vec<Value> = (0..n + 2)
                .map(|i| {
                    if model == "detect_bad_label" {
                        json!(n + 5)
                    } else {
                        json!(i.min(n - 1))
                    }
                })
                .collect();
            let datatype = if model == "detect_int" {
                "INT64"
            } else {
                "FP32"
            };
            Answer::Outputs(vec![
                fp32_output("boxes", &[n + 2, 4], &boxes),
                fp32_output("scores", &[n + 2], &vec![0.75; n + 2]),
                json!({"name": "labels", "shape": [n + 2], "datatype": datatype, "data": labels}),
            ])
        }
        other => Answer::Status(404, format!("unknown model {other}")),
    }
}

fn spawn_server() -> (KserveServer, Arc<Memory>) {
    let memory = Arc::new(Memory::default());
    let m = memory.clone();
    let server = spawn_kserve(Arc::new(move |model: &str, body: &Value| {
        answer(&m, model, body)
    }));
    (server, memory)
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
        binary_data: true,
        ca_cert: None,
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
    let (server, memory) = spawn_server();
    let url = server.url.clone();
    let img = noise_image(13, 9);
    let rel = model(&url, "relative").relative_geometry(&img).unwrap();
    for (i, p) in img.pixels().enumerate() {
        assert!((rel.depth.values_m[i] - formula(p)).abs() < 1e-5);
    }
    // Intrinsics keep every digit the answer carries (not rounded to float32).
    assert_eq!(rel.k_normalised.unwrap()[1][1], 1.2);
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
        *memory.prompts.lock().unwrap(),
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
        url: url.clone(),
        model: "relative".into(),
        version: Some("3".into()),
        timeout_s: 5.0,
        retries: 0,
        backoff_ms: 1,
        factor: 4,
        binary_data: true,
        ca_cert: None,
    };
    assert!(RemoteModel::new(versioned)
        .unwrap()
        .relative_geometry(&img)
        .is_ok());
    assert_eq!(
        server.calls("relative/versions/3"),
        1,
        "the versioned route"
    );
}

#[test]
fn an_overloaded_server_is_retried_with_backoff_and_a_dead_one_is_reported_as_transient() {
    let (server, memory) = spawn_server();
    let url = server.url.clone();
    let img = noise_image(4, 4);
    memory.flaky_failures_left.store(2, Ordering::SeqCst);
    assert!(model(&url, "flaky").relative_geometry(&img).is_ok());
    assert_eq!(server.calls("flaky"), 3);

    let err = model(&url, "down").relative_geometry(&img).unwrap_err();
    assert!(
        matches!(err, ModelError::Server { status: 503, .. }),
        "{err}"
    );
    assert!(
        err.is_transient() && err.to_string().contains("overloaded"),
        "{err}"
    );
    assert_eq!(server.calls("down"), 4, "the first attempt and 3 retries");

    // A 404 is the same next time: no retry, not transient.
    let err = model(&url, "nonexistent")
        .relative_geometry(&img)
        .unwrap_err();
    assert!(
        matches!(err, ModelError::Server { status: 404, .. }) && !err.is_transient(),
        "{err}"
    );
    assert_eq!(server.calls("nonexistent"), 1);
    // A gateway between is an outage (retried); 500 and 501 are the model's answer (a bug,
    // an unsupported feature), asked once and not transient.
    let err = model(&url, "gateway").relative_geometry(&img).unwrap_err();
    assert!(err.is_transient(), "{err}");
    assert_eq!(server.calls("gateway"), 4);
    for (name, status) in [("broken", 500), ("versioned", 501)] {
        let err = model(&url, name).relative_geometry(&img).unwrap_err();
        assert!(
            matches!(err, ModelError::Server { status: s, .. } if s == status)
                && !err.is_transient(),
            "{err}"
        );
        assert_eq!(server.calls(name), 1, "{name}");
    }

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
    let (server, _) = spawn_server();
    let url = server.url.clone();
    let slow = RemoteModel::new(RemoteConfig {
        url,
        model: "slow".into(),
        version: None,
        timeout_s: 0.3,
        retries: 1,
        backoff_ms: 10,
        factor: 4,
        binary_data: true,
        ca_cert: None,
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

/// Box-prompted segmentation: the boxes travel as FP32 [N, 4], masks come back as BOOL or
/// as FP32 logits (SAM's [N, 1, H, W]) with optional scores.
#[test]
fn box_prompted_masks_come_back_as_booleans_or_logits() {
    let (server, _) = spawn_server();
    let url = server.url.clone();
    let img = noise_image(12, 7);
    let boxes = [[1.0, 2.0, 4.0, 5.0], [6.0, 0.0, 11.0, 3.0]];
    let want = |b: &[f64; 4]| -> Vec<bool> {
        (0..7)
            .flat_map(|y| (0..12).map(move |x| (x, y)))
            .map(|(x, y)| {
                let (x, y) = (f64::from(x), f64::from(y));
                x >= b[0] && x <= b[2] && y >= b[1] && y <= b[3]
            })
            .collect()
    };
    for name in ["segment_bool", "segment_logits"] {
        let masks = model(&url, name).segment_boxes(&img, &boxes).unwrap();
        assert_eq!(masks.len(), 2, "{name}");
        for ((m, b), area) in masks.iter().zip(&boxes).zip([16, 24]) {
            assert_eq!((m.width, m.height), (12, 7), "{name}");
            assert_eq!(m.inside, want(b), "{name}");
            assert_eq!(m.inside.iter().filter(|i| **i).count(), area, "{name}");
        }
        let scores: Vec<f32> = masks.iter().map(|m| m.score).collect();
        let expected = if name == "segment_bool" {
            vec![1.0, 1.0]
        } else {
            vec![0.5, 0.6]
        };
        assert_eq!(scores, expected, "{name}");
    }
    assert!(model(&url, "segment_bool")
        .segment_boxes(&img, &[])
        .unwrap()
        .is_empty());
    let err = model(&url, "segment_short")
        .segment_boxes(&img, &boxes)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("output `masks`") && err.contains("expected [2, 7, 12]"),
        "{err}"
    );
}

/// Detection: the names go out as a BYTES tensor of one string each; boxes come back
/// clipped to the image, with their category's index (FP32 or INT64 labels); a box that is
/// only a line is dropped; a label past the names and a flipped box are named errors.
#[test]
fn detections_come_back_inside_the_image_with_their_category() {
    let (server, memory) = spawn_server();
    let url = server.url.clone();
    let img = noise_image(12, 7);
    let names = ["chair".to_string(), "potted plant".to_string()];
    for name in ["detect", "detect_int"] {
        let found = model(&url, name).detect(&img, &names).unwrap();
        let boxes: Vec<[f64; 4]> = found.iter().map(|d| d.xyxy).collect();
        assert_eq!(
            boxes,
            [
                [0.0, 1.0, 3.0, 4.0],
                [2.0, 1.0, 5.0, 4.0],
                [5.0, 2.0, 12.0, 6.0]
            ],
            "{name}"
        );
        let categories: Vec<usize> = found.iter().map(|d| d.category).collect();
        assert_eq!(categories, [0, 1, 1], "{name}");
        assert!(found.iter().all(|d| d.score == 0.75));
    }
    assert_eq!(
        memory.prompts.lock().unwrap()[..2],
        ["chair".to_string(), "potted plant".to_string()]
    );
    assert!(model(&url, "detect").detect(&img, &[]).unwrap().is_empty());
    let err = model(&url, "detect_bad_label")
        .detect(&img, &names)
        .unwrap_err();
    assert!(
        err.to_string()
            .contains("output `labels`: 7 is not an index of the 2"),
        "{err}"
    );
    let err = model(&url, "detect_flipped")
        .detect(&img, &names)
        .unwrap_err();
    assert!(err.to_string().contains("output `boxes`"), "{err}");
}

#[test]
fn wrong_answers_are_named_by_output_and_field() {
    let (server, _) = spawn_server();
    let url = server.url.clone();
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

/// A binary-extension answer decoded on its own: the JSON header of its length, then each
/// output's raw bytes in order (FP32 depth, BOOL masks); a header length past the answer
/// and raw sizes that do not add up are named.
#[test]
fn a_binary_answer_is_split_into_its_tensors() {
    use la3d_models::remote::Answer;
    let head = serde_json::to_vec(&json!({"outputs": [
        {"name": "depth", "shape": [2, 2], "datatype": "FP32", "parameters": {"binary_data_size": 16}},
        {"name": "masks", "shape": [1, 2, 2], "datatype": "BOOL", "parameters": {"binary_data_size": 4}},
    ]}))
    .unwrap();
    let mut answer = head.clone();
    for v in [1.0f32, 2.0, 3.0, 4.0] {
        answer.extend_from_slice(&v.to_le_bytes());
    }
    answer.extend_from_slice(&[1, 0, 1, 1]);
    let decoded = Answer::decode("m", &answer, Some(head.len()), &["depth", "masks"]).unwrap();
    assert_eq!(decoded.names(), vec!["depth", "masks"]);
    assert_eq!(
        decoded.depth(2, 2).unwrap().values_m,
        vec![1.0, 2.0, 3.0, 4.0]
    );
    assert_eq!(
        decoded.inside("masks").unwrap(),
        (vec![1, 2, 2], vec![true, false, true, true])
    );
    let past = Answer::decode("m", &answer, Some(answer.len() + 1), &[]).unwrap_err();
    assert!(past.to_string().contains("past the"), "{past}");
    let short =
        Answer::decode("m", &answer[..answer.len() - 2], Some(head.len()), &[]).unwrap_err();
    assert!(short.to_string().contains("binary_data_size 4"), "{short}");
    let missing = Answer::decode("m", &answer, Some(head.len()), &["points"]).unwrap_err();
    assert!(
        missing.to_string().contains("no output `points`"),
        "{missing}"
    );
}

/// An `https://` model server with a certificate of a private CA: reached with the models
/// file's `ca_cert` (relative to the file), refused with another CA's, and a `ca_cert`
/// that is missing or holds no certificate is a configuration error naming the file.
#[test]
fn an_https_server_is_reached_with_the_models_files_ca() {
    use la3d_models::config::{DepthBackend, ModelsConfig};
    let dir = la3d_testkit::temp_dir("remote-tls");
    let ca = la3d_testkit::tls::TestCa::create(&dir.join("ca"), &["127.0.0.1"]);
    let memory = Arc::new(Memory::default());
    let m = memory.clone();
    let server = la3d_testkit::kserve::spawn_kserve_tls(
        Arc::new(move |model: &str, body: &Value| answer(&m, model, body)),
        &ca.server_cert,
        &ca.server_key,
    );
    assert!(server.url.starts_with("https://"), "{}", server.url);
    let load = |ca_file: &str| {
        let file = dir.join("models.toml");
        std::fs::write(
            &file,
            format!(
                "[metric_depth]\nbackend = \"remote\"\nurl = \"{}\"\nmodel = \"metric\"\n\
                 retries = 0\nca_cert = \"{ca_file}\"\n",
                server.url
            ),
        )
        .unwrap();
        match ModelsConfig::load(&file).unwrap().metric_depth {
            DepthBackend::Remote(c) => c,
            other => panic!("{other:?}"),
        }
    };
    let config = load("ca/ca.pem");
    assert_eq!(config.ca_cert.as_deref(), Some(ca.ca.as_path()));
    let img = noise_image(13, 9);
    let met = RemoteModel::new(config)
        .unwrap()
        .metric_depth(&img, None)
        .unwrap();
    assert_eq!(met.depth.values_m.len(), 13 * 9);

    let refused = RemoteModel::new(load("ca/other-ca.pem"))
        .unwrap()
        .metric_depth(&img, None)
        .unwrap_err()
        .to_string();
    assert!(
        refused.to_lowercase().contains("certificate") && refused.contains("metric"),
        "{refused}"
    );
    for bad in ["ca/missing.pem", "models.toml"] {
        let message = match RemoteModel::new(load(bad)) {
            Ok(_) => panic!("{bad} was taken as a CA"),
            Err(e) => e.to_string(),
        };
        assert!(message.contains(bad), "{bad}: {message}");
    }
}
