//! The coordinator's HTTP API against a real server on a random port with a fresh
//! database (SQLite here; the service tests in the worker crate run both backends).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
use la3d_testkit::wait_for;

use std::path::Path;

use la3d_api::Client;
use la3d_coordinator::testing::{spawn_app, TestApp};
use la3d_coordinator::Config;
use la3d_store::Backend;
use la3d_synth::Profile;
use serde_json::{json, Value};

use la3d_testkit::temp_dir;

fn synth(dir: &Path, images: usize, seed: u64) {
    la3d_testkit::synth_into(dir, images, seed, Profile::Realistic);
}

fn submission(dir: &Path, name: &str) -> Value {
    json!({
        "name": name,
        "coco": dir.join("instances.json"),
        "images": dir.join("images"),
        "artifacts": dir.join("artifacts"),
    })
}

async fn app_with(config: Config) -> TestApp {
    spawn_app(Backend::Sqlite, config).await.unwrap()
}

fn rooted(dir: &Path) -> Config {
    Config {
        data_roots: vec![dir.to_path_buf()],
        ..Config::default()
    }
}

async fn post(app: &TestApp, path: &str, body: &Value, token: Option<&str>) -> (u16, Value) {
    let mut r = reqwest::Client::new().post(app.url(path)).json(body);
    if let Some(t) = token {
        r = r.bearer_auth(t);
    }
    let resp = r.send().await.unwrap();
    let status = resp.status().as_u16();
    let text = resp.text().await.unwrap();
    (
        status,
        serde_json::from_str(&text).unwrap_or(Value::String(text)),
    )
}

async fn get(app: &TestApp, path: &str, token: Option<&str>) -> (u16, Value) {
    let mut r = reqwest::Client::new().get(app.url(path));
    if let Some(t) = token {
        r = r.bearer_auth(t);
    }
    let resp = r.send().await.unwrap();
    let status = resp.status().as_u16();
    let text = resp.text().await.unwrap();
    (
        status,
        serde_json::from_str(&text).unwrap_or(Value::String(text)),
    )
}

#[tokio::test]
async fn submission_creates_jobs_records_skips_and_is_idempotent() {
    let dir = temp_dir("submit");
    synth(&dir, 4, 3);
    let app = app_with(rooted(&dir)).await;
    let (status, first) = post(&app, "/v1/datasets", &submission(&dir, "val"), None).await;
    assert_eq!(status, 201, "{first}");
    let p = &first["progress"];
    assert_eq!(p["state"], "queued");
    assert_eq!(p["images"], 4);
    let coco: Value =
        serde_json::from_slice(&std::fs::read(dir.join("instances.json")).unwrap()).unwrap();
    let total = coco["annotations"].as_array().unwrap().len() as i64;
    let skipped: i64 = p["skipped"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_i64().unwrap())
        .sum();
    assert_eq!(p["objects_total"], total);
    assert_eq!(p["selected"].as_i64().unwrap() + skipped, total, "{p}");
    assert!(
        skipped > 0,
        "the synthetic world has objects the rules skip: {p}"
    );
    assert_eq!(p["jobs"]["scene"]["available"], 4);
    assert_eq!(p["jobs"]["object"]["blocked"], p["selected"]);

    let (status, again) = post(&app, "/v1/datasets", &submission(&dir, "val"), None).await;
    assert_eq!(status, 200);
    assert_eq!(
        (again["id"].clone(), again["created"].clone()),
        (first["id"].clone(), json!(false))
    );
    let (_, list) = get(&app, "/v1/datasets", None).await;
    assert_eq!(list["datasets"].as_array().unwrap().len(), 1);
    let id = first["id"].as_i64().unwrap();
    let (status, skipped_list) = get(&app, &format!("/v1/datasets/{id}/skipped"), None).await;
    assert_eq!(status, 200);
    assert_eq!(skipped_list.as_array().unwrap().len() as i64, skipped);
    assert!(skipped_list[0]["code"].is_string());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[tokio::test]
async fn bad_submissions_get_json_errors_with_stable_codes() {
    let dir = temp_dir("bad");
    synth(&dir, 1, 4);
    let outside = temp_dir("outside");
    std::fs::write(outside.join("instances.json"), "{}").unwrap();
    let app = app_with(rooted(&dir)).await;
    // A FIFO as the COCO file used to hang the request (read until a writer came).
    let fifo = dir.join("fifo.json");
    let made = std::process::Command::new("mkfifo").arg(&fifo).status();
    assert!(made.is_ok_and(|s| s.success()), "mkfifo");
    let cases = [
        (
            json!({"name": "x", "coco": fifo, "images": dir.join("images")}),
            400,
            "bad_dataset",
        ),
        (
            json!({"name": "x", "coco": outside.join("instances.json"), "images": dir.join("images")}),
            403,
            "path_outside_roots",
        ),
        (
            json!({"name": "x", "coco": format!("{}/images/../instances.json", dir.display()), "images": dir.join("images")}),
            403,
            "path_outside_roots",
        ),
        (
            json!({"name": "x", "coco": "https://example.com/instances.json", "images": dir.join("images")}),
            400,
            "bad_request",
        ),
        (
            // An object store the coordinator has no root in.
            json!({"name": "x", "coco": "s3://bucket/instances.json", "images": dir.join("images")}),
            403,
            "path_outside_roots",
        ),
        (
            json!({"name": "x", "coco": dir.join("missing.json"), "images": dir.join("images")}),
            400,
            "bad_dataset",
        ),
        (json!({"name": "x", "coco": 3}), 400, "bad_request"),
        (
            // An opening at x4,000,000,000 would run without end.
            json!({"name": "x", "coco": dir.join("instances.json"), "images": dir.join("images"), "selection": {"upscale": 4_000_000_000u32}}),
            400,
            "bad_request",
        ),
        (
            json!({"name": "x", "coco": dir.join("instances.json"), "images": dir.join("images"), "selection": {"opening_px": 0}}),
            400,
            "bad_request",
        ),
        (
            json!({"name": "x", "coco": dir.join("instances.json"), "images": dir.join("images"), "colour": 1}),
            400,
            "bad_request",
        ),
        (
            json!({"name": "x", "coco": dir.join("instances.json"), "images": dir.join("images"), "pipeline": {"pnp_iterations": "many"}}),
            400,
            "bad_request",
        ),
    ];
    for (body, status, code) in cases {
        let (got, answer) = post(&app, "/v1/datasets", &body, None).await;
        assert_eq!(
            (got, answer["error"]["code"].as_str()),
            (status, Some(code)),
            "{body} -> {answer}"
        );
        assert!(answer["error"]["message"]
            .as_str()
            .is_some_and(|m| !m.is_empty()));
    }
    // Outside the roots, a file that exists and one that does not get the same answer, and
    // a link inside them that leads out is refused without saying where it leads.
    std::os::unix::fs::symlink(outside.join("instances.json"), dir.join("link.json")).unwrap();
    let outside_answers: Vec<(u16, Value)> = futures_util::future::join_all(
        [
            outside.join("instances.json"),
            outside.join("no-such.json"),
            outside.join("no-such-folder/instances.json"),
            dir.join("link.json"),
        ]
        .map(|coco| {
            let body = json!({"name": "x", "coco": coco, "images": dir.join("images")});
            let app = &app;
            async move { post(app, "/v1/datasets", &body, None).await }
        }),
    )
    .await;
    for (status, answer) in &outside_answers {
        assert_eq!(
            (*status, answer["error"]["code"].as_str()),
            (403, Some("path_outside_roots")),
            "{answer}"
        );
    }
    let link_message = outside_answers[3].1["error"]["message"].as_str().unwrap();
    assert!(
        link_message.contains("link.json")
            && !link_message.contains(&*outside.display().to_string()),
        "{link_message}"
    );
    // A broken COCO file: the error names the file, the record and the field.
    let broken = dir.join("broken.json");
    std::fs::write(
        &broken,
        r#"{"images": [{"id": 1, "file_name": "a.jpg", "width": 4, "height": 3}],
            "categories": [{"id": 1, "name": "chair"}],
            "annotations": [{"id": 8, "image_id": 1, "category_id": 1, "bbox": [0, "x", 1, 1]}]}"#,
    )
    .unwrap();
    let (status, answer) = post(
        &app,
        "/v1/datasets",
        &json!({"name": "broken", "coco": broken, "images": dir.join("images")}),
        None,
    )
    .await;
    assert_eq!(status, 400);
    let message = answer["error"]["message"].as_str().unwrap();
    assert!(
        message.contains("broken.json")
            && message.contains("annotation 8")
            && message.contains("bbox"),
        "{message}"
    );
    // A file with no annotations (the key left out, or empty) has nothing to label: a
    // named error, where it made a dataset of zero objects that was done at once.
    for (file, text) in [
        (
            "no-annotations.json",
            r#"{"images": [{"id": 1, "file_name": "a.jpg", "width": 4, "height": 3}], "categories": [{"id": 1, "name": "chair"}]}"#,
        ),
        (
            "empty-annotations.json",
            r#"{"images": [{"id": 1, "file_name": "a.jpg", "width": 4, "height": 3}], "categories": [{"id": 1, "name": "chair"}], "annotations": []}"#,
        ),
    ] {
        std::fs::write(dir.join(file), text).unwrap();
        let (status, answer) = post(
            &app,
            "/v1/datasets",
            &json!({"name": file, "coco": dir.join(file), "images": dir.join("images")}),
            None,
        )
        .await;
        assert_eq!(
            (status, answer["error"]["code"].as_str()),
            (400, Some("bad_dataset")),
            "{answer}"
        );
        let message = answer["error"]["message"].as_str().unwrap();
        assert!(
            message.contains(file) && message.contains("field `annotations`"),
            "{message}"
        );
    }
    let (status, answer) = get(&app, "/v1/datasets/77", None).await;
    assert_eq!(
        (status, answer["error"]["code"].as_str()),
        (404, Some("not_found"))
    );
    let (status, answer) = get(&app, "/v1/datasets/seven", None).await;
    assert_eq!(
        (status, answer["error"]["code"].as_str()),
        (400, Some("bad_request"))
    );
    let (status, answer) = post(
        &app,
        "/v1/jobs/claim",
        &json!({"worker": "w", "kinds": ["paint"], "max": 1}),
        None,
    )
    .await;
    assert_eq!(
        (status, answer["error"]["code"].as_str()),
        (400, Some("bad_request"))
    );
    std::fs::remove_dir_all(&dir).unwrap();
    std::fs::remove_dir_all(&outside).unwrap();
}

/// A submission may name one of the deployment's models configurations and nothing
/// else: a library to link, a model file to read or a server to send images to, given in
/// the body, is refused, and what the workers lease carries only the name.
#[tokio::test]
async fn submissions_name_models_and_cannot_choose_libraries_files_or_servers() {
    let dir = temp_dir("models-by-name");
    synth(&dir, 1, 5);
    let mut models = la3d_models::ModelCatalogue::default();
    let deployment =
        json!({"elevation": {"backend": "remote", "url": "http://127.0.0.1:9/", "model": "elev"}});
    models
        .insert("cpu", serde_json::from_value(deployment).unwrap())
        .unwrap();
    let app = app_with(Config {
        models,
        ..rooted(&dir)
    })
    .await;
    let with_models = |models: Value| {
        let mut body = submission(&dir, "m");
        body["models"] = models;
        body
    };
    let hostile = [
        json!({"onnxruntime": "/tmp/libevil.so"}),
        json!({"metric_depth": {"backend": "onnx", "model": "/etc/passwd", "input": "i", "output": "o", "output_kind": "depth"}}),
        json!({"elevation": {"backend": "remote", "url": "http://attacker.example:80", "model": "x"}}),
    ];
    for models in hostile {
        let (status, answer) = post(&app, "/v1/datasets", &with_models(models.clone()), None).await;
        assert_eq!(
            (status, answer["error"]["code"].as_str()),
            (400, Some("bad_request")),
            "{models} -> {answer}"
        );
        let message = answer["error"]["message"].as_str().unwrap();
        assert!(message.contains("models"), "{message}");
    }
    let (status, answer) = post(&app, "/v1/datasets", &with_models(json!("gpu")), None).await;
    assert_eq!(
        (status, answer["error"]["code"].as_str()),
        (400, Some("unknown_models")),
        "{answer}"
    );
    let message = answer["error"]["message"].as_str().unwrap();
    assert!(
        message.contains("\"gpu\"") && message.contains("known: cpu"),
        "{message}"
    );
    let (_, list) = get(&app, "/v1/datasets", None).await;
    assert_eq!(list["datasets"].as_array().unwrap().len(), 0, "{list}");

    let (status, answer) = post(&app, "/v1/datasets", &with_models(json!("cpu")), None).await;
    assert_eq!(status, 201, "{answer}");
    let (status, claimed) = post(
        &app,
        "/v1/jobs/claim",
        &json!({"worker": "w", "kinds": ["scene"], "max": 1}),
        None,
    )
    .await;
    assert_eq!(status, 200, "{claimed}");
    let spec = &claimed["jobs"][0]["dataset_spec"];
    assert_eq!(spec["models"], "cpu", "{spec}");
    assert!(!spec.to_string().contains("127.0.0.1:9"), "{spec}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Each role's token is enforced on its own: a coordinator given only a worker token
/// still refuses the workers' routes without it (they were all open), and a token that
/// differs only in its last byte is refused.
#[tokio::test]
async fn a_worker_token_alone_still_guards_the_workers_routes() {
    let dir = temp_dir("auth-worker-only");
    synth(&dir, 1, 5);
    let app = app_with(Config {
        worker_token: Some("worker-secret".into()),
        ..rooted(&dir)
    })
    .await;
    let claim = json!({"worker": "w", "kinds": ["scene"], "max": 1});
    let (status, answer) = post(&app, "/v1/jobs/claim", &claim, None).await;
    assert_eq!(
        (status, answer["error"]["code"].as_str()),
        (401, Some("unauthorized")),
        "{answer}"
    );
    let (status, _) = post(&app, "/v1/jobs/claim", &claim, Some("worker-secreT")).await;
    assert_eq!(status, 401);
    let (status, _) = post(&app, "/v1/jobs/claim", &claim, Some("worker-secret")).await;
    assert_eq!(status, 200);
    // Any token closes every other role's routes to its own token: with no admin token,
    // submitting is closed to everyone (it used to be open to anyone).
    for token in [None, Some("worker-secret")] {
        let (status, answer) = post(&app, "/v1/datasets", &submission(&dir, "d"), token).await;
        assert_eq!(status, 403, "{token:?}: {answer}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// An annotator token alone: submitting, cancelling, opening a review and listing workers
/// are closed (they needed no token), and the start-up note says exactly that.
#[tokio::test]
async fn an_annotator_token_alone_opens_only_the_review() {
    let dir = temp_dir("auth-annotator-only");
    synth(&dir, 1, 5);
    let config = Config {
        annotator_token: Some("annotator-secret".into()),
        ..rooted(&dir)
    };
    let note = config.access_note();
    assert_eq!(
        note,
        "submitting, cancelling, retrying, opening reviews and listing workers: closed: no \
         --admin-token is set; reading datasets and reviewing: the \
         annotator or the admin token; the workers' job routes: closed: no --admin-token nor \
         --worker-token is set"
    );
    let app = app_with(config).await;
    for token in [None, Some("annotator-secret")] {
        for (path, body) in [
            ("/v1/datasets", submission(&dir, "d")),
            ("/v1/datasets/1/cancel", json!({})),
            ("/v1/datasets/1/review", json!({})),
            (
                "/v1/jobs/claim",
                json!({"worker": "w", "kinds": ["scene"], "max": 1}),
            ),
        ] {
            let (status, answer) = post(&app, path, &body, token).await;
            assert_eq!(status, 403, "{path} {token:?}: {answer}");
        }
        let (status, answer) = get(&app, "/v1/workers", token).await;
        assert_eq!(status, 403, "workers {token:?}: {answer}");
    }
    let (status, _) = get(&app, "/v1/datasets", None).await;
    assert_eq!(status, 401);
    let (status, answer) = get(&app, "/v1/datasets", Some("annotator-secret")).await;
    assert_eq!(status, 200, "{answer}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[tokio::test]
async fn tokens_separate_submitters_from_workers_and_bodies_are_limited() {
    let dir = temp_dir("auth");
    synth(&dir, 1, 5);
    let app = app_with(Config {
        admin_token: Some("admin-secret".into()),
        worker_token: Some("worker-secret".into()),
        body_limit: 4096,
        ..rooted(&dir)
    })
    .await;
    let claim = json!({"worker": "w", "kinds": ["scene"], "max": 1});
    let (status, answer) = post(&app, "/v1/jobs/claim", &claim, None).await;
    assert_eq!(
        (status, answer["error"]["code"].as_str()),
        (401, Some("unauthorized"))
    );
    let (status, _) = post(&app, "/v1/jobs/claim", &claim, Some("wrong")).await;
    assert_eq!(status, 401);
    let (status, _) = post(&app, "/v1/jobs/claim", &claim, Some("worker-secret")).await;
    assert_eq!(status, 200);
    let (status, answer) = post(
        &app,
        "/v1/datasets",
        &submission(&dir, "d"),
        Some("worker-secret"),
    )
    .await;
    assert_eq!(
        (status, answer["error"]["code"].as_str()),
        (403, Some("forbidden"))
    );
    let (status, _) = get(&app, "/v1/datasets", None).await;
    assert_eq!(status, 401);
    let (status, _) = post(
        &app,
        "/v1/datasets",
        &submission(&dir, "d"),
        Some("admin-secret"),
    )
    .await;
    assert_eq!(status, 201);
    for open in ["/healthz", "/readyz", "/metrics", "/v1/openapi.json"] {
        assert_eq!(get(&app, open, None).await.0, 200, "{open}");
    }
    let big = json!({"worker": "w".repeat(10_000), "kinds": ["scene"], "max": 1});
    let (status, answer) = post(&app, "/v1/jobs/claim", &big, Some("worker-secret")).await;
    assert_eq!(
        (status, answer["error"]["code"].as_str()),
        (413, Some("payload_too_large"))
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn listening_beyond_loopback_requires_both_tokens() {
    let open = Config::default();
    assert!(open
        .check_exposure(&"127.0.0.1:80".parse().unwrap())
        .is_ok());
    assert!(open.check_exposure(&"0.0.0.0:80".parse().unwrap()).is_err());
    let half = Config {
        admin_token: Some("a".into()),
        ..Config::default()
    };
    assert!(half.check_exposure(&"0.0.0.0:80".parse().unwrap()).is_err());
    let both = Config {
        worker_token: Some("w".into()),
        ..half
    };
    assert!(both.check_exposure(&"0.0.0.0:80".parse().unwrap()).is_ok());
}

/// Resolves `$ref`s into the document's components.
fn resolve<'a>(doc: &'a Value, schema: &'a Value) -> &'a Value {
    match schema.get("$ref").and_then(Value::as_str) {
        Some(r) => {
            let name = r.trim_start_matches("#/components/schemas/");
            &doc["components"]["schemas"][name]
        }
        None => schema,
    }
}

/// Checks `value` against the subset of JSON Schema the document uses: types, required
/// properties, nested objects, arrays, `oneOf` of null.
fn conforms(doc: &Value, schema: &Value, value: &Value, at: &str) -> Result<(), String> {
    let schema = resolve(doc, schema);
    if let Some(options) = schema.get("oneOf").and_then(Value::as_array) {
        return if options.iter().any(|o| conforms(doc, o, value, at).is_ok()) {
            Ok(())
        } else {
            Err(format!("{at}: {value} matches none of {options:?}"))
        };
    }
    let types: Vec<&str> = match &schema["type"] {
        Value::String(t) => vec![t.as_str()],
        Value::Array(ts) => ts.iter().filter_map(Value::as_str).collect(),
        _ => vec![],
    };
    let type_ok = types.is_empty()
        || types.iter().any(|t| match *t {
            "object" => value.is_object(),
            "array" => value.is_array(),
            "string" => value.is_string(),
            "integer" => value.is_i64() || value.is_u64(),
            "number" => value.is_number(),
            "boolean" => value.is_boolean(),
            "null" => value.is_null(),
            _ => true,
        });
    if !type_ok {
        return Err(format!("{at}: {value} is not {types:?}"));
    }
    if let (Some(obj), Some(required)) = (value.as_object(), schema["required"].as_array()) {
        for r in required.iter().filter_map(Value::as_str) {
            if !obj.contains_key(r) {
                return Err(format!("{at}: missing required `{r}`"));
            }
        }
    }
    if let (Some(obj), Some(props)) = (value.as_object(), schema["properties"].as_object()) {
        for (k, v) in obj {
            match props.get(k) {
                Some(s) => conforms(doc, s, v, &format!("{at}.{k}"))?,
                None => return Err(format!("{at}: `{k}` is not in the schema")),
            }
        }
    }
    if let (Some(items), Some(extra)) = (value.as_array(), schema.get("items")) {
        for (i, v) in items.iter().enumerate() {
            conforms(doc, extra, v, &format!("{at}[{i}]"))?;
        }
    }
    if let (Some(obj), Some(extra)) = (value.as_object(), schema.get("additionalProperties")) {
        if extra.is_object() {
            for (k, v) in obj {
                conforms(doc, extra, v, &format!("{at}.{k}"))?;
            }
        }
    }
    Ok(())
}

#[tokio::test]
async fn the_openapi_document_covers_every_route_and_answers_match_it() {
    let dir = temp_dir("openapi");
    synth(&dir, 2, 6);
    let app = app_with(rooted(&dir)).await;
    let (status, doc) = get(&app, "/v1/openapi.json", None).await;
    assert_eq!(status, 200);
    assert!(doc["openapi"].as_str().unwrap().starts_with("3."));
    // The served document is the routes' own, as committed.
    assert_eq!(
        doc,
        serde_json::to_value(la3d_coordinator::openapi::document()).unwrap()
    );
    let served: Vec<(String, String)> = doc["paths"]
        .as_object()
        .unwrap()
        .iter()
        .flat_map(|(path, item)| {
            item.as_object()
                .unwrap()
                .keys()
                .map(move |method| (method.clone(), path.clone()))
        })
        .collect();
    assert_eq!(served.len(), 31, "{served:?}");
    for (method, path) in &served {
        // Every documented route is served (no 404 or 405 from the router itself).
        let url = app.url(&path.replace("{id}", "1").replace("{image}", "1"));
        let client = reqwest::Client::new();
        let resp = if method.as_str() == "get" {
            client.get(url).send().await.unwrap()
        } else {
            client.post(url).json(&json!({})).send().await.unwrap()
        };
        assert_ne!(resp.status().as_u16(), 405, "{method} {path}");
        if resp.status().as_u16() == 404 {
            let body: Value = resp.json().await.unwrap();
            assert_eq!(
                body["error"]["code"], "not_found",
                "{method} {path}: router 404"
            );
        }
    }
    // Live answers conform to their documented schemas.
    let schema_of = |path: &str, method: &str, status: &str| {
        doc["paths"][path][method]["responses"][status]["content"]["application/json"]["schema"]
            .clone()
    };
    let (status, submitted) = post(&app, "/v1/datasets", &submission(&dir, "d"), None).await;
    assert_eq!(status, 201);
    conforms(
        &doc,
        &schema_of("/v1/datasets", "post", "201"),
        &submitted,
        "submit",
    )
    .unwrap();
    let (_, list) = get(&app, "/v1/datasets", None).await;
    conforms(
        &doc,
        &schema_of("/v1/datasets", "get", "200"),
        &list,
        "list",
    )
    .unwrap();
    let (_, claimed) = post(
        &app,
        "/v1/jobs/claim",
        &json!({"worker": "w", "kinds": ["scene"], "max": 1}),
        None,
    )
    .await;
    conforms(
        &doc,
        &schema_of("/v1/jobs/claim", "post", "200"),
        &claimed,
        "claim",
    )
    .unwrap();
    let job = &claimed["jobs"][0];
    let (_, beat) = post(
        &app,
        &format!("/v1/jobs/{}/heartbeat", job["id"]),
        &json!({"token": job["lease_token"]}),
        None,
    )
    .await;
    conforms(
        &doc,
        &schema_of("/v1/jobs/{id}/heartbeat", "post", "200"),
        &beat,
        "heartbeat",
    )
    .unwrap();
    let (status, lost) = post(
        &app,
        &format!("/v1/jobs/{}/heartbeat", job["id"]),
        &json!({"token": "stale"}),
        None,
    )
    .await;
    assert_eq!(status, 409);
    conforms(
        &doc,
        &schema_of("/v1/jobs/{id}/heartbeat", "post", "409"),
        &lost,
        "409",
    )
    .unwrap();
    let (_, failed) = post(
        &app,
        &format!("/v1/jobs/{}/fail", job["id"]),
        &json!({"token": job["lease_token"], "error": {"code": "corrupt", "message": "m", "transient": false}}),
        None,
    )
    .await;
    conforms(
        &doc,
        &schema_of("/v1/jobs/{id}/fail", "post", "200"),
        &failed,
        "fail",
    )
    .unwrap();
    let id = submitted["id"].as_i64().unwrap();
    let (_, failures) = get(&app, &format!("/v1/datasets/{id}/failures"), None).await;
    conforms(
        &doc,
        &schema_of("/v1/datasets/{id}/failures", "get", "200"),
        &failures,
        "failures",
    )
    .unwrap();
    assert_eq!(failures["groups"][0]["code"], "corrupt");
    let (_, workers) = get(&app, "/v1/workers", None).await;
    conforms(
        &doc,
        &schema_of("/v1/workers", "get", "200"),
        &workers,
        "workers",
    )
    .unwrap();
    // The checker itself rejects what does not conform.
    assert!(conforms(
        &doc,
        &schema_of("/v1/workers", "get", "200"),
        &json!({"workers": [{"id": 3}]}),
        "w"
    )
    .is_err());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[tokio::test]
async fn metrics_report_jobs_by_state_and_counters() {
    let dir = temp_dir("metrics");
    synth(&dir, 2, 7);
    let app = app_with(rooted(&dir)).await;
    post(&app, "/v1/datasets", &submission(&dir, "d"), None).await;
    let (_, claimed) = post(
        &app,
        "/v1/jobs/claim",
        &json!({"worker": "w", "kinds": ["scene"], "max": 1}),
        None,
    )
    .await;
    let job = &claimed["jobs"][0];
    post(
        &app,
        &format!("/v1/jobs/{}/complete", job["id"]),
        &json!({"token": "stale", "success": {"outcome": "ok", "result": {}}}),
        None,
    )
    .await;
    let text = reqwest::get(app.url("/metrics"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    for needle in [
        "la3d_jobs{kind=\"scene\",state=\"running\"} 1",
        "la3d_jobs{kind=\"scene\",state=\"available\"} 1",
        "la3d_stale_results_total 1",
        "la3d_lease_expiries_total 0",
        "la3d_attempts_total 1",
        "la3d_workers_active 1",
    ] {
        assert!(text.contains(needle), "{needle} missing from\n{text}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Heartbeats and completions posted at once are written in batches (one transaction each)
/// and still answered one by one under their own leases: good ones 200 / 204, those of a
/// wrong token 409, the late ones counted stale. `/metrics` counts the requests written
/// and the transactions they took; `write_batch: 1` writes each on its own.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn requests_posted_at_once_are_batched_and_answered_each_on_its_lease() {
    for write_batch in [la3d_coordinator::batch::DEFAULT_BATCH, 1] {
        let dir = temp_dir("batched");
        synth(&dir, 4, 11);
        let app = app_with(Config {
            write_batch,
            ..rooted(&dir)
        })
        .await;
        post(&app, "/v1/datasets", &submission(&dir, "d"), None).await;
        let (_, claimed) = post(
            &app,
            "/v1/jobs/claim",
            &json!({"worker": "w", "kinds": ["scene"], "max": 4}),
            None,
        )
        .await;
        let jobs: Vec<(i64, String)> = claimed["jobs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|j| {
                (
                    j["id"].as_i64().unwrap(),
                    j["lease_token"].as_str().unwrap().to_string(),
                )
            })
            .collect();
        assert_eq!(jobs.len(), 4);
        let send = |path: String, body: Value| {
            let app = &app;
            async move { post(app, &path, &body, None).await.0 }
        };
        let beats = jobs.iter().flat_map(|(id, token)| {
            [
                send(format!("/v1/jobs/{id}/heartbeat"), json!({"token": token})),
                send(
                    format!("/v1/jobs/{id}/heartbeat"),
                    json!({"token": "not-its-token"}),
                ),
            ]
        });
        let statuses = futures_util::future::join_all(beats).await;
        assert_eq!(statuses, [200, 409].repeat(4), "heartbeats");
        let completes = jobs.iter().flat_map(|(id, token)| {
            let success = json!({"outcome": "ok", "result": {"image": id}});
            [
                send(
                    format!("/v1/jobs/{id}/complete"),
                    json!({"token": token, "success": success}),
                ),
                send(
                    format!("/v1/jobs/{id}/complete"),
                    json!({"token": "not-its-token", "success": success}),
                ),
            ]
        });
        let statuses = futures_util::future::join_all(completes).await;
        assert_eq!(statuses, [204, 409].repeat(4), "completions");
        let text = reqwest::get(app.url("/metrics"))
            .await
            .unwrap()
            .text()
            .await
            .unwrap();
        let metric = |name: &str| -> u64 {
            text.lines()
                .find_map(|l| l.strip_prefix(&format!("{name} ")))
                .and_then(|v| v.parse().ok())
                .unwrap_or_else(|| panic!("no {name} in\n{text}"))
        };
        assert_eq!(metric("la3d_completions_written_total"), 8);
        assert_eq!(metric("la3d_heartbeats_written_total"), 8);
        assert_eq!(metric("la3d_stale_results_total"), 4);
        let batches = metric("la3d_completions_batches_total");
        if write_batch == 1 {
            assert_eq!(batches, 8);
            assert_eq!(metric("la3d_heartbeats_batches_total"), 8);
        } else {
            assert!((1..=8).contains(&batches), "{batches}");
        }
        let (_, progress) = get(&app, "/v1/datasets/1", None).await;
        assert_eq!(progress["jobs"]["scene"]["succeeded"], 4, "{progress}");
    }
}

/// A raw HTTP/1.1 exchange: what was sent, and what came back before the server closed the
/// connection or `wait` passed (the status line's code, or `None` if nothing came back).
async fn raw_exchange(app: &TestApp, request: &[u8], wait: Duration) -> (Option<u16>, Duration) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let addr = app.base.trim_start_matches("http://").to_string();
    let mut stream = tokio::net::TcpStream::connect(addr).await.unwrap();
    stream.write_all(request).await.unwrap();
    let started = std::time::Instant::now();
    let mut answer = Vec::new();
    let _ = tokio::time::timeout(wait, stream.read_to_end(&mut answer)).await;
    let text = String::from_utf8_lossy(&answer);
    let status = text.split_whitespace().nth(1).and_then(|s| s.parse().ok());
    (status, started.elapsed())
}

use std::time::Duration;

/// Cross-site request forgery: a page on another site can send a form or `text/plain` POST
/// without a preflight. With no tokens (loopback), such a POST to `/cancel` used to cancel
/// the run. Now every state change must be JSON and same-origin, and the dataset lives on.
#[tokio::test]
async fn cross_site_posts_cannot_cancel_a_dataset_and_other_hosts_are_not_answered() {
    let dir = temp_dir("csrf");
    synth(&dir, 2, 5);
    let app = app_with(Config {
        allowed_hosts: Some(vec!["localhost".into(), "127.0.0.1".into(), "::1".into()]),
        ..rooted(&dir)
    })
    .await;
    let (status, body) = post(&app, "/v1/datasets", &submission(&dir, "val"), None).await;
    assert_eq!(status, 201, "{body}");
    let id = body["id"].as_i64().unwrap();
    let cancel = app.url(&format!("/v1/datasets/{id}/cancel"));
    let client = reqwest::Client::new();
    let host = app.base.trim_start_matches("http://").to_string();
    let attempts: Vec<(&str, reqwest::RequestBuilder, u16)> = vec![
        (
            "a text/plain POST from another site",
            client
                .post(&cancel)
                .header("Content-Type", "text/plain")
                .header("Origin", "http://evil.example")
                .body("{}"),
            403,
        ),
        (
            "a text/plain POST without an Origin",
            client
                .post(&cancel)
                .header("Content-Type", "text/plain")
                .body("{}"),
            415,
        ),
        (
            "a form POST",
            client
                .post(&cancel)
                .header("Content-Type", "application/x-www-form-urlencoded")
                .body("a=1"),
            415,
        ),
        ("a POST with no body type", client.post(&cancel), 415),
        (
            "a JSON POST from another origin",
            client
                .post(&cancel)
                .header("Origin", "http://evil.example")
                .json(&json!({})),
            403,
        ),
        (
            "a JSON POST a browser marks cross-site",
            client
                .post(&cancel)
                .header("Sec-Fetch-Site", "cross-site")
                .json(&json!({})),
            403,
        ),
        (
            "a JSON POST addressed to a rebound name",
            client
                .post(&cancel)
                .header("Host", "evil.example")
                .json(&json!({})),
            421,
        ),
    ];
    for (what, request, want) in attempts {
        let answer = request.send().await.unwrap();
        let status = answer.status().as_u16();
        let body: Value = answer.json().await.unwrap();
        assert_eq!(status, want, "{what}: {body}");
        assert!(body["error"]["code"].is_string(), "{what}: {body}");
    }
    let (_, progress) = get(&app, &format!("/v1/datasets/{id}"), None).await;
    assert_eq!(progress["state"], "queued", "{progress}");
    // DNS rebinding: a GET under another name is not answered either.
    let answer = client
        .get(app.url("/v1/datasets"))
        .header("Host", "evil.example:80")
        .send()
        .await
        .unwrap();
    assert_eq!(answer.status().as_u16(), 421);
    // The dashboard's own request (same origin, JSON) does what it asks.
    let answer = client
        .post(&cancel)
        .header("Origin", format!("http://{host}"))
        .header("Sec-Fetch-Site", "same-origin")
        .json(&json!({}))
        .send()
        .await
        .unwrap();
    assert_eq!(answer.status().as_u16(), 200);
    let (_, progress) = get(&app, &format!("/v1/datasets/{id}"), None).await;
    assert_eq!(progress["state"], "cancelled", "{progress}");
    // A cancelled dataset's dead jobs stay dead until it is resumed on purpose.
    let (status, body) = post(
        &app,
        &format!("/v1/datasets/{id}/retry-failed"),
        &json!({}),
        None,
    )
    .await;
    assert_eq!(
        (status, body["error"]["code"].as_str()),
        (409, Some("dataset_cancelled")),
        "{body}"
    );
    let (status, body) = post(&app, &format!("/v1/datasets/{id}/resume"), &json!({}), None).await;
    assert_eq!(status, 200, "{body}");
    assert!(body["jobs"].as_i64().unwrap() > 0, "{body}");
    let (_, progress) = get(&app, &format!("/v1/datasets/{id}"), None).await;
    assert_eq!(progress["state"], "queued", "{progress}");
}

/// Slow clients: headers that never finish, a connection left idle, a body declared large
/// and stalled, and more connections than the limit. Each is closed by the server within
/// its timeout, and the server goes on answering others.
#[tokio::test]
async fn slow_and_idle_clients_are_cut_off_and_connections_are_limited() {
    let app = app_with(Config {
        limits: la3d_coordinator::ConnectionLimits {
            header_timeout: Duration::from_millis(600),
            body_timeout: Duration::from_millis(600),
            max_connections: 8,
        },
        ..Config::default()
    })
    .await;
    let long = Duration::from_secs(10);
    // Slowloris: the request line and one header, then nothing.
    let (status, took) = raw_exchange(
        &app,
        b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-a: 1\r\n",
        long,
    )
    .await;
    assert!(took < Duration::from_secs(3), "held {took:?} ({status:?})");
    // Idle keep-alive after one answer: closed after the header timeout too.
    let (status, took) = raw_exchange(
        &app,
        b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n",
        long,
    )
    .await;
    assert_eq!(status, Some(200));
    assert!(
        took < Duration::from_secs(3),
        "an idle connection held {took:?}"
    );
    // A body declared at 15 MB that stops after 10 bytes: 408, and the connection closes.
    let (status, took) = raw_exchange(
        &app,
        b"POST /v1/datasets HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\nContent-Length: 15000000\r\n\r\n{\"name\": 1",
        long,
    )
    .await;
    assert_eq!(status, Some(408));
    assert!(
        took < Duration::from_secs(3),
        "a stalled body held {took:?}"
    );
    // The limit: 8 idle connections hold every slot; a ninth is closed at once, unanswered.
    let addr = app.base.trim_start_matches("http://").to_string();
    let mut held = Vec::new();
    for _ in 0..8 {
        held.push(tokio::net::TcpStream::connect(&addr).await.unwrap());
    }
    // Once the server has taken all eight (it accepts them as it gets to them), a ninth
    // is closed at once, unanswered.
    let ninth = || async {
        raw_exchange(
            &app,
            b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n",
            Duration::from_millis(400),
        )
        .await
    };
    wait_for(
        "a connection beyond the limit refused",
        Duration::from_secs(10),
        || async { ninth().await.0.is_none() },
    )
    .await;
    let (status, took) = ninth().await;
    assert_eq!(status, None, "answered beyond the limit");
    assert!(
        took < Duration::from_millis(400),
        "not closed at once: {took:?}"
    );
    // Once the idle ones time out (1 s), the server answers again.
    let client = reqwest::Client::new();
    wait_for(
        "an answer after the idle connections timed out",
        Duration::from_secs(10),
        || async {
            client
                .get(app.url("/healthz"))
                .send()
                .await
                .is_ok_and(|r| r.status() == 200)
        },
    )
    .await;
    let (_, metrics) = get(&app, "/metrics", None).await;
    assert!(
        metrics
            .as_str()
            .unwrap()
            .lines()
            .any(|l| l.starts_with("la3d_connections_refused_total ") && !l.ends_with(" 0")),
        "{metrics}"
    );
    drop(held);
}

/// The pipeline names a missing scene output with the code the store acts on.
#[test]
fn the_pipeline_and_the_store_agree_on_the_missing_scene_code() {
    assert_eq!(
        la3d_pipeline::jobs::SCENE_OUTPUT_MISSING,
        la3d_store::SCENE_OUTPUT_MISSING
    );
}

/// Progress is computed once per interval however many clients ask: 300 concurrent requests
/// for the list and for one dataset cost a handful of computations, answers stay the same,
/// and a cancel made here shows at once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn many_progress_requests_share_one_computation() {
    let dir = temp_dir("progress-cache");
    synth(&dir, 2, 11);
    let app = app_with(Config {
        progress_cache_ms: 60_000,
        ..rooted(&dir)
    })
    .await;
    let (status, body) = post(&app, "/v1/datasets", &submission(&dir, "p"), None).await;
    assert_eq!(status, 201, "{body}");
    let id = body["id"].as_i64().unwrap();
    let computed = |metrics: &Value| -> u64 {
        metrics
            .as_str()
            .unwrap()
            .lines()
            .find_map(|l| l.strip_prefix("la3d_progress_computations_total "))
            .unwrap()
            .parse()
            .unwrap()
    };
    let before = computed(&get(&app, "/metrics", None).await.1);
    let client = reqwest::Client::new();
    let mut requests = Vec::new();
    for i in 0..300 {
        let url = if i % 2 == 0 {
            app.url("/v1/datasets")
        } else {
            app.url(&format!("/v1/datasets/{id}"))
        };
        let client = client.clone();
        requests.push(tokio::spawn(async move {
            let r = client.get(url).send().await.unwrap();
            assert_eq!(r.status().as_u16(), 200);
            r.json::<Value>().await.unwrap()
        }));
    }
    let mut answers = Vec::new();
    for r in requests {
        answers.push(r.await.unwrap());
    }
    let after = computed(&get(&app, "/metrics", None).await.1);
    assert!(
        after - before <= 2,
        "{} computations for 300 requests",
        after - before
    );
    assert!(answers.iter().step_by(2).all(|a| a == &answers[0]));
    assert_eq!(answers[1]["state"], "queued");
    let (status, _) = post(&app, &format!("/v1/datasets/{id}/cancel"), &json!({}), None).await;
    assert_eq!(status, 200);
    let (_, progress) = get(&app, &format!("/v1/datasets/{id}"), None).await;
    assert_eq!(progress["state"], "cancelled", "{progress}");
}

/// The committed document is what the routes generate: a change to the API shows in review
/// as a change to `services/coordinator/openapi.json`. `LA3D_BLESS=1` rewrites it.
#[test]
fn the_committed_openapi_document_is_the_generated_one() {
    let generated = la3d_coordinator::openapi::document_text();
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("openapi.json");
    if std::env::var_os("LA3D_BLESS").is_some() {
        std::fs::write(&path, &generated).unwrap();
        return;
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    let first_difference = committed
        .lines()
        .zip(generated.lines())
        .position(|(a, b)| a != b)
        .map_or(
            committed.lines().count().min(generated.lines().count()),
            |i| i,
        );
    assert!(
        committed == generated,
        "{} differs from the document the routes generate, from line {}:\n  committed: {:?}\n  generated: {:?}\n\
         review the API change, then run: LA3D_BLESS=1 cargo test -p la3d-coordinator --test api openapi",
        path.display(),
        first_difference + 1,
        committed.lines().nth(first_difference),
        generated.lines().nth(first_difference),
    );
}

// The pure helpers' known answers (here rather than in the library: a unit-test build of
// the library compiles all of it a second time, a minute of a cold CI run).

#[test]
fn nearest_rank_percentiles() {
    let mut v: Vec<f64> = (1..=100).rev().map(f64::from).collect();
    let p = la3d_coordinator::progress::percentiles(&mut v).unwrap();
    assert_eq!(
        (p.count, p.p50, p.p90, p.p99, p.max),
        (100, 50.0, 90.0, 99.0, 100.0)
    );
    assert_eq!(
        la3d_coordinator::progress::percentiles(&mut [7.0])
            .unwrap()
            .p50,
        7.0
    );
    assert!(la3d_coordinator::progress::percentiles(&mut []).is_none());
}

#[test]
fn host_names_lose_their_port_and_brackets() {
    assert_eq!(
        la3d_coordinator::guard::host_name("127.0.0.1:8080"),
        "127.0.0.1"
    );
    assert_eq!(la3d_coordinator::guard::host_name("[::1]:8080"), "::1");
    assert_eq!(la3d_coordinator::guard::host_name("LocalHost"), "localhost");
    assert_eq!(
        la3d_coordinator::guard::host_name("evil.example.:80"),
        "evil.example"
    );
    assert_eq!(la3d_coordinator::guard::host_name(""), "");
}

#[test]
fn cross_site_requests_are_told_apart_from_same_origin_ones() {
    let with = |pairs: &[(&'static str, &'static str)]| {
        let mut h = axum::http::HeaderMap::new();
        for (k, v) in pairs {
            h.insert(*k, axum::http::HeaderValue::from_static(v));
        }
        h
    };
    let host = Some("127.0.0.1:8080");
    assert!(
        la3d_coordinator::guard::cross_site(&with(&[]), host).is_none(),
        "curl sends no Origin"
    );
    assert!(la3d_coordinator::guard::cross_site(
        &with(&[("origin", "http://127.0.0.1:8080")]),
        host
    )
    .is_none());
    assert!(
        la3d_coordinator::guard::cross_site(&with(&[("origin", "http://evil.example")]), host)
            .is_some()
    );
    assert!(la3d_coordinator::guard::cross_site(&with(&[("origin", "null")]), host).is_some());
    assert!(la3d_coordinator::guard::cross_site(
        &with(&[("origin", "http://127.0.0.1:9999")]),
        host
    )
    .is_some());
    assert!(
        la3d_coordinator::guard::cross_site(&with(&[("sec-fetch-site", "cross-site")]), host)
            .is_some()
    );
    assert!(
        la3d_coordinator::guard::cross_site(&with(&[("sec-fetch-site", "same-site")]), host)
            .is_some()
    );
    assert!(
        la3d_coordinator::guard::cross_site(&with(&[("sec-fetch-site", "same-origin")]), host)
            .is_none()
    );
}

#[test]
fn only_plain_short_ids_are_kept() {
    assert!(la3d_coordinator::telemetry::sane("worker-1/job-42"));
    assert!(la3d_coordinator::telemetry::sane("0123456789abcdef"));
    assert!(!la3d_coordinator::telemetry::sane(""));
    assert!(!la3d_coordinator::telemetry::sane(&"a".repeat(65)));
    assert!(!la3d_coordinator::telemetry::sane("id with spaces"));
    assert!(!la3d_coordinator::telemetry::sane("line\nbreak"));
    assert_eq!(la3d_coordinator::telemetry::fresh_id().len(), 16);
}

// HTTPS: the coordinator with a certificate of a test CA (`la3d_testkit::tls`).

fn tls_config(ca: &la3d_testkit::tls::TestCa, client_ca: bool) -> Config {
    let read = la3d_testkit::tls::TestCa::read;
    let client_ca = client_ca.then(|| read(&ca.ca));
    Config {
        tls: Some(
            la3d_coordinator::tls::server_config(
                &read(&ca.server_cert),
                &read(&ca.server_key),
                client_ca.as_deref(),
            )
            .unwrap(),
        ),
        limits: la3d_coordinator::ConnectionLimits {
            header_timeout: Duration::from_millis(500),
            max_connections: 2,
            ..Default::default()
        },
        ..Config::default()
    }
}

fn tls_client(app: &TestApp, ca: Option<&Path>, identity: Option<(&Path, &Path)>) -> Client {
    let read = la3d_testkit::tls::TestCa::read;
    let identity_pem = identity.map(|(cert, key)| [read(cert), read(key)].join(&b'\n'));
    Client::with_tls(
        &app.base,
        None,
        Duration::from_secs(5),
        &la3d_api::client::ClientTls {
            ca_pem: ca.map(read),
            identity_pem,
        },
    )
    .unwrap()
}

/// A client that trusts the test CA is served; one that trusts another CA, or the system's
/// roots, is refused at the handshake and told why; a plain-HTTP request gets no answer; a
/// connection that never starts its handshake is closed after the header timeout, so at a
/// limit of two connections such clients cannot hold the server.
#[tokio::test]
async fn https_serves_clients_that_trust_its_ca_and_refuses_the_rest() {
    let dir = temp_dir("tls");
    let ca = la3d_testkit::tls::TestCa::create(dir.path(), &["127.0.0.1", "localhost"]);
    let app = app_with(tls_config(&ca, false)).await;
    assert!(app.base.starts_with("https://127.0.0.1:"), "{}", app.base);

    let trusted = tls_client(&app, Some(&ca.ca), None);
    assert_eq!(trusted.datasets().await.unwrap().datasets.len(), 0);

    for (what, client) in [
        ("another CA", tls_client(&app, Some(&ca.other_ca), None)),
        ("the system's roots", tls_client(&app, None, None)),
    ] {
        let err = client.datasets().await.unwrap_err().to_string();
        assert!(
            err.to_lowercase().contains("certificate"),
            "trusting {what}: {err}"
        );
    }
    let plain = app.base.replace("https://", "http://");
    assert!(reqwest::get(format!("{plain}/healthz")).await.is_err());

    // Two connections that send nothing hold both slots, until the header timeout.
    let addr = app.base.trim_start_matches("https://").to_string();
    let silent: Vec<_> = [0, 1]
        .iter()
        .map(|_| std::net::TcpStream::connect(&addr).unwrap())
        .collect();
    // Answered again once the header timeout closes them.
    wait_for(
        "an answer after the silent connections timed out",
        Duration::from_secs(15),
        || async {
            trusted
                .datasets()
                .await
                .is_ok_and(|d| d.datasets.is_empty())
        },
    )
    .await;
    drop(silent);

    let metrics = reqwest::Client::builder()
        .tls_certs_only(
            reqwest::Certificate::from_pem_bundle(&la3d_testkit::tls::TestCa::read(&ca.ca))
                .unwrap(),
        )
        .build()
        .unwrap()
        .get(app.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let failed = metrics
        .lines()
        .find_map(|l| l.strip_prefix("la3d_tls_handshakes_failed_total "))
        .and_then(|n| n.parse::<u64>().ok());
    assert!(failed.is_some_and(|n| n >= 5), "{metrics}");
}

/// With a client CA, only clients that show a certificate it signed get an answer.
#[tokio::test]
async fn client_certificates_are_required_when_a_client_ca_is_given() {
    let dir = temp_dir("mtls");
    let ca = la3d_testkit::tls::TestCa::create(dir.path(), &["127.0.0.1"]);
    let app = app_with(tls_config(&ca, true)).await;
    let without = tls_client(&app, Some(&ca.ca), None);
    assert!(without.datasets().await.is_err());
    let with = tls_client(&app, Some(&ca.ca), Some((&ca.client_cert, &ca.client_key)));
    assert_eq!(with.datasets().await.unwrap().datasets.len(), 0);
    // A server certificate is not a client's: signed by the CA, but for the other purpose.
    let wrong = tls_client(&app, Some(&ca.ca), Some((&ca.server_cert, &ca.server_key)));
    assert!(wrong.datasets().await.is_err());
}

/// With every connection slot of the API held by idle clients, the probe listener still
/// answers liveness, readiness and metrics; the API's port refuses meanwhile.
#[tokio::test]
async fn probes_are_answered_on_their_own_listener_when_clients_hold_every_slot() {
    let url = la3d_store::testing::fresh_url(Backend::Sqlite)
        .await
        .unwrap();
    let store = std::sync::Arc::new(la3d_store::SqlStore::connect(&url).await.unwrap());
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let probes = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let (api, probe) = (listener.local_addr().unwrap(), probes.local_addr().unwrap());
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let config = Config {
        limits: la3d_coordinator::ConnectionLimits {
            header_timeout: Duration::from_secs(20),
            max_connections: 3,
            ..Default::default()
        },
        ..Config::default()
    };
    let server = tokio::spawn(la3d_coordinator::serve_with_probes(
        store,
        config,
        listener,
        Some(probes),
        async {
            let _ = stopped.await;
        },
    ));
    let held: Vec<_> = (0..3)
        .map(|_| std::net::TcpStream::connect(api).unwrap())
        .collect();
    let client = reqwest::Client::builder()
        .timeout(Duration::from_secs(5))
        .build()
        .unwrap();
    // Once the API has taken the three, it answers no other (the probes are tried then).
    wait_for("the API at its limit", Duration::from_secs(10), || async {
        client
            .get(format!("http://{api}/healthz"))
            .send()
            .await
            .is_err()
    })
    .await;
    for path in ["/healthz", "/readyz", "/metrics"] {
        let answer = client
            .get(format!("http://{probe}{path}"))
            .send()
            .await
            .unwrap();
        assert_eq!(answer.status(), 200, "{path}");
    }
    // Only those: the probe port serves no dataset route.
    let answer = client
        .get(format!("http://{probe}/v1/datasets"))
        .send()
        .await
        .unwrap();
    assert_eq!(answer.status(), 404);
    drop(held);
    let _ = stop.send(());
    server.await.unwrap().unwrap();
}

/// The pages cannot be framed by another site, run only their own scripts (inline blocks
/// by hash, never `'unsafe-inline'`), and are not sniffed as another type.
#[tokio::test]
async fn the_pages_refuse_framing_and_foreign_scripts() {
    let dir = temp_dir("page-policy");
    let app = app_with(rooted(&dir)).await;
    for path in ["/", "/review"] {
        let resp = reqwest::get(app.url(path)).await.unwrap();
        assert_eq!(resp.status(), 200, "{path}");
        let header = |name: &str| {
            resp.headers()
                .get(name)
                .and_then(|v| v.to_str().ok())
                .unwrap_or_default()
                .to_string()
        };
        assert_eq!(header("x-frame-options"), "DENY", "{path}");
        assert_eq!(header("x-content-type-options"), "nosniff", "{path}");
        let csp = header("content-security-policy");
        assert!(csp.contains("frame-ancestors 'none'"), "{path}: {csp}");
        let scripts = csp
            .split(';')
            .find(|d| d.trim_start().starts_with("script-src"))
            .unwrap_or_default()
            .to_string();
        assert!(scripts.contains("'self'"), "{path}: {csp}");
        assert!(!scripts.contains("unsafe"), "{path}: {csp}");
        let body = resp.text().await.unwrap();
        // One hash per inline block of the page served.
        let inline =
            body.matches("<script>").count() + body.matches("<script type=\"importmap\">").count();
        assert!(inline > 0, "{path}");
        assert_eq!(scripts.matches("'sha256-").count(), inline, "{path}: {csp}");
    }
}
