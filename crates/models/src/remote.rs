//! Models behind any server of the Open Inference Protocol (KServe v2 REST:
//! `POST {url}/v2/models/{model}[/versions/{version}]/infer` with JSON tensors), so models
//! served by Triton, KServe, MLServer or TorchServe plug in without glue.
//!
//! Each capability has fixed tensor names (the README's table):
//!
//! | capability        | inputs                                   | outputs                                    |
//! |-------------------|------------------------------------------|--------------------------------------------|
//! | relative geometry | `image`                                  | `depth` FP32 [H, W]; `intrinsics` FP32 [3, 3] normalised, optional |
//! | metric depth      | `image`, `focal_px` FP32 [1] when known  | `depth` FP32 [H, W], metres                |
//! | super-resolution  | `image`                                  | `image`                                    |
//! | amodal completion | `image` (RGBA), `prompt` (text)          | `image` (RGBA)                             |
//! | elevation         | `image` (RGBA)                           | `elevation_deg` FP32 [1]                   |
//! | image to 3D       | `image` (RGBA)                           | `mesh` BYTES [1], GLB                      |
//! | matcher           | `query`, `reference`                     | `matches` FP32 [N, 4]: query u, v, reference u, v |
//! | segmentation      | `image`, `boxes` FP32 [N, 4] (x0, y0, x1, y1) | `masks` BOOL, UINT8 or FP32 [N, H, W] (FP32: logits, inside above 0); `scores` FP32 [N], optional |
//! | detection         | `image`, `categories` BYTES [K] (names)  | `boxes` FP32 [N, 4] (x0, y0, x1, y1); `scores` FP32 [N]; `labels` [N], indices into `categories` |
//!
//! Images travel as BYTES tensors of shape [1] holding a PNG, base64-encoded in the JSON
//! (marked `"content_type": "base64"` in the tensor's parameters, MLServer's convention);
//! text travels as a plain string. Transport failures, timeouts, 429, 502, 503 and 504 are
//! retried with capped exponential backoff; other answers are final.

use std::collections::HashMap;
use std::io::Cursor;
use std::sync::Arc;
use std::time::Duration;

use base64::engine::general_purpose::STANDARD as BASE64;
use base64::Engine;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::{
    AmodalCompletionModel, BoxMask, DepthMap, Detection, DetectionModel, ElevationModel,
    ImageTo3dModel, MatcherModel, MetricDepth, MetricDepthModel, ModelError, PixelMatch,
    RelativeGeometry, RelativeGeometryModel, RgbImage, RgbaImage, SegmentationModel,
    SuperResolutionModel,
};

fn default_timeout_s() -> f64 {
    120.0
}
fn default_retries() -> u32 {
    3
}
fn default_backoff_ms() -> u64 {
    500
}
fn default_factor() -> u32 {
    4
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RemoteConfig {
    /// The server's base address, e.g. `http://triton:8000`.
    pub url: String,
    pub model: String,
    #[serde(default)]
    pub version: Option<String>,
    /// Per request, seconds.
    #[serde(default = "default_timeout_s")]
    pub timeout_s: f64,
    /// Further attempts after the first.
    #[serde(default = "default_retries")]
    pub retries: u32,
    /// Wait before the first retry; doubled each time, at most 30 s.
    #[serde(default = "default_backoff_ms")]
    pub backoff_ms: u64,
    /// Super-resolution only: the factor the model upscales by (checked on each answer).
    #[serde(default = "default_factor")]
    pub factor: u32,
    /// Ask for outputs in the binary tensor data extension (Triton's and KServe's
    /// `binary_data_output`): raw little-endian tensors after the JSON header instead of
    /// numbers in JSON. A server that does not speak it answers in JSON, which is read.
    #[serde(default = "default_binary")]
    pub binary_data: bool,
    /// HTTPS: trust only the certificate authorities in this PEM file (relative to the
    /// models file) for the server's certificate; absent: the system's roots.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ca_cert: Option<std::path::PathBuf>,
}

fn default_binary() -> bool {
    true
}

/// A decoded output tensor: its values as JSON, or its raw bytes from the binary
/// extension.
#[derive(Debug, Clone)]
struct OutputTensor {
    shape: Vec<usize>,
    datatype: String,
    data: Vec<Value>,
    raw: Option<Vec<u8>>,
    base64: bool,
}

/// Bytes and answers a remote model has received, for benchmarks.
#[derive(Debug, Default)]
pub struct Traffic {
    pub requests: std::sync::atomic::AtomicU64,
    pub request_bytes: std::sync::atomic::AtomicU64,
    pub response_bytes: std::sync::atomic::AtomicU64,
}

/// One model on a server of the protocol; serves whichever capability it is configured
/// for.
pub struct RemoteModel {
    config: RemoteConfig,
    name: String,
    agent: ureq::Agent,
    pub traffic: Traffic,
}

/// A request input.
pub enum Input<'a> {
    Png(&'a [u8]),
    Text(&'a str),
    /// BYTES [K], one string each.
    Texts(&'a [String]),
    Fp32 {
        shape: Vec<usize>,
        data: Vec<f32>,
    },
}

/// The certificates of a `ca_cert` file.
fn read_ca(
    name: &str,
    path: &std::path::Path,
) -> Result<Vec<ureq::tls::Certificate<'static>>, ModelError> {
    let shown = path.display();
    let pem = std::fs::read(path)
        .map_err(|e| ModelError::config(name, format!("ca_cert {shown}: {e}")))?;
    let mut certs = Vec::new();
    for item in ureq::tls::parse_pem(&pem) {
        match item {
            Ok(ureq::tls::PemItem::Certificate(cert)) => certs.push(cert),
            Ok(_) => {}
            Err(e) => return Err(ModelError::config(name, format!("ca_cert {shown}: {e}"))),
        }
    }
    if certs.is_empty() {
        return Err(ModelError::config(
            name,
            format!("ca_cert {shown}: no CERTIFICATE block"),
        ));
    }
    Ok(certs)
}

impl RemoteModel {
    pub fn new(config: RemoteConfig) -> Result<Self, ModelError> {
        let name = format!("{} at {}", config.model, config.url);
        let timeout = Duration::try_from_secs_f64(config.timeout_s)
            .ok()
            .filter(|_| config.timeout_s > 0.0)
            .ok_or_else(|| {
                ModelError::config(&name, "timeout_s must be a positive number of seconds")
            })?;
        let roots = match &config.ca_cert {
            None => ureq::tls::RootCerts::PlatformVerifier,
            Some(path) => ureq::tls::RootCerts::new_with_certs(&read_ca(&name, path)?),
        };
        let tls = ureq::tls::TlsConfig::builder()
            .provider(ureq::tls::TlsProvider::Rustls)
            .root_certs(roots)
            // ring, as everywhere in la3d: ureq's own default would be aws-lc (a cmake
            // build; see `la3d_coordinator::tls::provider`).
            .unversioned_rustls_crypto_provider(Arc::new(
                #[allow(deprecated)]
                rustls::crypto::ring::default_provider(),
            ))
            .build();
        let agent = ureq::Agent::config_builder()
            .timeout_global(Some(timeout))
            .tls_config(tls)
            .http_status_as_error(false)
            .build()
            .into();
        Ok(Self {
            config,
            name,
            agent,
            traffic: Traffic::default(),
        })
    }

    fn endpoint(&self) -> String {
        let base = self.config.url.trim_end_matches('/');
        match &self.config.version {
            Some(v) => format!("{base}/v2/models/{}/versions/{v}/infer", self.config.model),
            None => format!("{base}/v2/models/{}/infer", self.config.model),
        }
    }

    /// One inference: inputs by name; every output back (the request names none, so
    /// optional outputs arrive too), after checking the `required` ones are there.
    fn infer(&self, inputs: &[(&str, Input)], required: &[&str]) -> Result<Answer, ModelError> {
        let mut body = json!({
            "inputs": inputs.iter().map(|(name, input)| match input {
                Input::Png(bytes) => json!({
                    "name": name, "shape": [1], "datatype": "BYTES",
                    "parameters": {"content_type": "base64"},
                    "data": [BASE64.encode(bytes)],
                }),
                Input::Text(text) => json!({
                    "name": name, "shape": [1], "datatype": "BYTES",
                    "parameters": {"content_type": "str"},
                    "data": [text],
                }),
                Input::Texts(texts) => json!({
                    "name": name, "shape": [texts.len()], "datatype": "BYTES",
                    "parameters": {"content_type": "str"},
                    "data": texts,
                }),
                Input::Fp32 { shape, data } => json!({
                    "name": name, "shape": shape, "datatype": "FP32", "data": data,
                }),
            }).collect::<Vec<_>>(),
        });
        if self.config.binary_data {
            body["parameters"] = json!({"binary_data_output": true});
        }
        // The protocol makes the id optional, but KServe models commonly answer with
        // `response_id=payload.id` and KServe then refuses a missing one (500).
        static NEXT_ID: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
        let id = NEXT_ID.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        body["id"] = json!(format!("la3d-{}-{id}", std::process::id()));
        let (answer, json_length) = self.post_with_retries(&body)?;
        Answer::decode(&self.name, &answer, json_length, required)
    }

    /// The answer's bytes and, for a binary-extension answer, the length of its JSON part.
    fn post_with_retries(&self, body: &Value) -> Result<(Vec<u8>, Option<usize>), ModelError> {
        use std::sync::atomic::Ordering::Relaxed;
        let url = self.endpoint();
        let request = serde_json::to_vec(body)
            .map_err(|e| ModelError::bad(&self.name, format!("encoding the request: {e}")))?;
        let attempts = self.config.retries + 1;
        let mut wait = Duration::from_millis(self.config.backoff_ms);
        let mut last = String::new();
        for attempt in 1..=attempts {
            let sent = self
                .agent
                .post(&url)
                .header("Content-Type", "application/json")
                .send(&request[..]);
            self.traffic.requests.fetch_add(1, Relaxed);
            self.traffic
                .request_bytes
                .fetch_add(request.len() as u64, Relaxed);
            match sent {
                Ok(mut response) => {
                    let status = response.status().as_u16();
                    let json_length = response
                        .headers()
                        .get("inference-header-content-length")
                        .and_then(|v| v.to_str().ok())
                        .and_then(|v| v.trim().parse::<usize>().ok());
                    let bytes = response
                        .body_mut()
                        .with_config()
                        .limit(1 << 30)
                        .read_to_vec();
                    if let Ok(b) = &bytes {
                        self.traffic
                            .response_bytes
                            .fetch_add(b.len() as u64, Relaxed);
                    }
                    match (status, bytes) {
                        (200, Ok(b)) => return Ok((b, json_length)),
                        (200, Err(e)) => last = format!("reading the answer: {e}"),
                        (status, bytes) => {
                            let message = bytes
                                .ok()
                                .and_then(|b| serde_json::from_slice::<Value>(&b).ok())
                                .and_then(|v| {
                                    v.get("error").and_then(Value::as_str).map(String::from)
                                })
                                .unwrap_or_else(|| "no error message".into());
                            let err = ModelError::Server {
                                model: self.name.clone(),
                                status,
                                message,
                            };
                            if !err.is_transient() || attempt == attempts {
                                return Err(err);
                            }
                            last = err.to_string();
                        }
                    }
                }
                Err(e) => last = e.to_string(),
            }
            if attempt < attempts {
                std::thread::sleep(wait);
                wait = (wait * 2).min(Duration::from_secs(30));
            }
        }
        Err(ModelError::Unreachable {
            model: self.name.clone(),
            attempts,
            message: last,
        })
    }
}

/// A decoded answer of the protocol (JSON, or the binary tensor extension's JSON header and
/// raw tensors): its outputs by name, read the way each capability needs them. Public for
/// the fuzz target of Open Inference Protocol answers.
#[derive(Debug)]
pub struct Answer {
    model: String,
    outputs: HashMap<String, OutputTensor>,
}

impl Answer {
    /// Decodes `answer` (`json_length`: the `Inference-Header-Content-Length` of a binary
    /// answer) and checks that the `required` outputs are there.
    pub fn decode(
        model: &str,
        answer: &[u8],
        json_length: Option<usize>,
        required: &[&str],
    ) -> Result<Self, ModelError> {
        // With the binary extension the JSON part comes first, its length in a header, and
        // the tensors' bytes follow in the order of the outputs that have them.
        let (head, mut tail) = match json_length {
            Some(n) if n <= answer.len() => answer.split_at(n),
            Some(n) => {
                return Err(ModelError::bad(
                    model,
                    format!(
                        "Inference-Header-Content-Length {n} is past the {} bytes answered",
                        answer.len()
                    ),
                ))
            }
            None => (answer, &[][..]),
        };
        let v: Value = serde_json::from_slice(head)
            .map_err(|e| ModelError::bad(model, format!("not JSON: {e}")))?;
        let list = v
            .get("outputs")
            .and_then(Value::as_array)
            .ok_or_else(|| ModelError::bad(model, "no `outputs` array"))?;
        let mut found = HashMap::new();
        for (i, o) in list.iter().enumerate() {
            let field = |f: &str| ModelError::bad(model, format!("outputs[{i}]: no `{f}`"));
            let name = o
                .get("name")
                .and_then(Value::as_str)
                .ok_or_else(|| field("name"))?;
            let shape = o
                .get("shape")
                .and_then(Value::as_array)
                .ok_or_else(|| field("shape"))?
                .iter()
                .map(|d| d.as_u64().map(|d| d as usize))
                .collect::<Option<Vec<usize>>>()
                .ok_or_else(|| {
                    ModelError::bad(
                        model,
                        format!("output `{name}`: `shape` is not a list of sizes"),
                    )
                })?;
            let datatype = o
                .get("datatype")
                .and_then(Value::as_str)
                .ok_or_else(|| field("datatype"))?;
            let expected = shape
                .iter()
                .try_fold(1usize, |n, d| n.checked_mul(*d))
                .ok_or_else(|| {
                    ModelError::bad(model, format!("output `{name}`: shape {shape:?} overflows"))
                })?;
            let binary_size = o
                .pointer("/parameters/binary_data_size")
                .and_then(Value::as_u64);
            let mut data = Vec::new();
            let mut raw = None;
            match binary_size {
                Some(size) => {
                    let size = usize::try_from(size).unwrap_or(usize::MAX);
                    if size > tail.len() {
                        return Err(ModelError::bad(
                            model,
                            format!(
                                "output `{name}`: binary_data_size {size}, but {} bytes follow",
                                tail.len()
                            ),
                        ));
                    }
                    let (mine, rest) = tail.split_at(size);
                    raw = Some(mine.to_vec());
                    tail = rest;
                }
                None => {
                    flatten(o.get("data").ok_or_else(|| field("data"))?, &mut data);
                    if data.len() != expected {
                        return Err(ModelError::bad(
                            model,
                            format!("output `{name}`: {} values for shape {shape:?}", data.len()),
                        ));
                    }
                }
            }
            let base64 = o
                .pointer("/parameters/content_type")
                .and_then(Value::as_str)
                .is_none_or(|t| t == "base64");
            found.insert(
                name.to_string(),
                OutputTensor {
                    shape,
                    datatype: datatype.to_string(),
                    data,
                    raw,
                    base64,
                },
            );
        }
        for o in required {
            if !found.contains_key(*o) {
                let have: Vec<&String> = found.keys().collect();
                return Err(ModelError::bad(
                    model,
                    format!("no output `{o}` (the answer has {have:?})"),
                ));
            }
        }
        Ok(Answer {
            model: model.to_string(),
            outputs: found,
        })
    }

    /// Whether the answer has an output of this name.
    pub fn has(&self, name: &str) -> bool {
        self.outputs.contains_key(name)
    }

    /// The outputs' names, sorted.
    pub fn names(&self) -> Vec<&str> {
        let mut names: Vec<&str> = self.outputs.keys().map(String::as_str).collect();
        names.sort_unstable();
        names
    }

    pub fn fp32(&self, name: &str) -> Result<(Vec<usize>, Vec<f32>), ModelError> {
        let (shape, values) = self.floats(name)?;
        Ok((shape, values.into_iter().map(|v| v as f32).collect()))
    }

    /// An FP32 or FP64 output at its own precision (intrinsics must not lose digits).
    pub fn floats(&self, name: &str) -> Result<(Vec<usize>, Vec<f64>), ModelError> {
        // `infer` checked that every requested output is present.
        let Some(t) = self.outputs.get(name) else {
            return Err(ModelError::bad(&self.model, format!("no output `{name}`")));
        };
        if t.datatype != "FP32" && t.datatype != "FP64" {
            return Err(ModelError::bad(
                &self.model,
                format!("output `{name}`: datatype {}, expected FP32", t.datatype),
            ));
        }
        if let Some(raw) = &t.raw {
            let width = if t.datatype == "FP32" { 4 } else { 8 };
            let count: usize = t.shape.iter().product();
            if count.checked_mul(width) != Some(raw.len()) {
                return Err(ModelError::bad(
                    &self.model,
                    format!(
                        "output `{name}`: {} binary bytes for {} {} values",
                        raw.len(),
                        count,
                        t.datatype
                    ),
                ));
            }
            let values = raw
                .chunks_exact(width)
                .map(|c| match c {
                    [a, b, c, d] => f64::from(f32::from_le_bytes([*a, *b, *c, *d])),
                    _ => {
                        let mut eight = [0u8; 8];
                        eight.copy_from_slice(c);
                        f64::from_le_bytes(eight)
                    }
                })
                .collect();
            return Ok((t.shape.clone(), values));
        }
        let values = t
            .data
            .iter()
            .map(|v| match v {
                Value::Number(n) => n.as_f64(),
                // JSON has no NaN; servers write invalid pixels as null.
                Value::Null => Some(f64::NAN),
                _ => None,
            })
            .collect::<Option<Vec<f64>>>()
            .ok_or_else(|| {
                ModelError::bad(
                    &self.model,
                    format!("output `{name}`: a value is not a number"),
                )
            })?;
        Ok((t.shape.clone(), values))
    }

    pub fn bytes(&self, name: &str) -> Result<Vec<u8>, ModelError> {
        let Some(t) = self.outputs.get(name) else {
            return Err(ModelError::bad(&self.model, format!("no output `{name}`")));
        };
        if let (Some(raw), "BYTES") = (&t.raw, t.datatype.as_str()) {
            // One element: its length (4 bytes, little-endian), then its bytes.
            let element = raw
                .split_first_chunk::<4>()
                .map(|(len, rest)| (u32::from_le_bytes(*len) as usize, rest))
                .filter(|(len, rest)| *len == rest.len() && t.shape.iter().product::<usize>() == 1);
            return match element {
                Some((_, bytes)) => Ok(bytes.to_vec()),
                None => Err(ModelError::bad(
                    &self.model,
                    format!("output `{name}`: expected one binary BYTES element"),
                )),
            };
        }
        if t.datatype != "BYTES" || t.data.len() != 1 {
            return Err(ModelError::bad(
                &self.model,
                format!(
                    "output `{name}`: {} with {} elements, expected one BYTES element",
                    t.datatype,
                    t.data.len()
                ),
            ));
        }
        let Some(text) = t.data[0].as_str() else {
            return Err(ModelError::bad(
                &self.model,
                format!("output `{name}`: element is not a string"),
            ));
        };
        if !t.base64 {
            return Ok(text.as_bytes().to_vec());
        }
        BASE64
            .decode(text)
            .map_err(|e| ModelError::bad(&self.model, format!("output `{name}`: not base64: {e}")))
    }

    pub fn depth(&self, width: u32, height: u32) -> Result<DepthMap, ModelError> {
        let (shape, values) = self.fp32("depth")?;
        let core: Vec<usize> = shape.iter().copied().skip_while(|d| *d == 1).collect();
        if core != [height as usize, width as usize] {
            return Err(ModelError::bad(
                &self.model,
                format!(
                    "output `depth`: shape {shape:?}, expected [{height}, {width}] (the image's)"
                ),
            ));
        }
        let values = values
            .into_iter()
            .map(|v| {
                if DepthMap::is_valid_value(v) {
                    v
                } else {
                    DepthMap::INVALID
                }
            })
            .collect();
        Ok(DepthMap {
            width,
            height,
            values_m: values,
        })
    }

    /// An index output: INT32 or INT64, or whole numbers in FP32 / FP64 (what a server
    /// that sends every tensor as float gives).
    pub fn integers(&self, name: &str) -> Result<Vec<i64>, ModelError> {
        let Some(t) = self.outputs.get(name) else {
            return Err(ModelError::bad(&self.model, format!("no output `{name}`")));
        };
        let bad = |what: String| ModelError::bad(&self.model, format!("output `{name}`: {what}"));
        match t.datatype.as_str() {
            "FP32" | "FP64" => {
                let (_, values) = self.floats(name)?;
                values
                    .into_iter()
                    .map(|x| {
                        if x.fract() == 0.0 && x.abs() < 9.0e15 {
                            Ok(x as i64)
                        } else {
                            Err(bad(format!("{x} is not a whole number")))
                        }
                    })
                    .collect()
            }
            "INT32" | "INT64" => match &t.raw {
                Some(raw) => {
                    let width = if t.datatype == "INT32" { 4 } else { 8 };
                    if raw.len() % width != 0 {
                        return Err(bad(format!(
                            "{} binary bytes for {}",
                            raw.len(),
                            t.datatype
                        )));
                    }
                    Ok(raw
                        .chunks_exact(width)
                        .map(|c| match c {
                            [a, b, c, d] => i64::from(i32::from_le_bytes([*a, *b, *c, *d])),
                            _ => {
                                let mut eight = [0u8; 8];
                                eight.copy_from_slice(c);
                                i64::from_le_bytes(eight)
                            }
                        })
                        .collect())
                }
                None => t
                    .data
                    .iter()
                    .map(|v| {
                        v.as_i64()
                            .ok_or_else(|| bad(format!("{v} is not an integer")))
                    })
                    .collect(),
            },
            other => Err(bad(format!(
                "datatype {other}, expected INT32, INT64 or FP32"
            ))),
        }
    }

    /// A BOOL, UINT8 or FP32 output as inside / outside (FP32 are logits, as SAM's
    /// `mask_threshold` of 0 reads them).
    pub fn inside(&self, name: &str) -> Result<(Vec<usize>, Vec<bool>), ModelError> {
        let Some(t) = self.outputs.get(name) else {
            return Err(ModelError::bad(&self.model, format!("no output `{name}`")));
        };
        match t.datatype.as_str() {
            "FP32" | "FP64" => {
                let (shape, v) = self.floats(name)?;
                return Ok((shape, v.into_iter().map(|x| x > 0.0).collect()));
            }
            "BOOL" | "UINT8" => {}
            other => {
                return Err(ModelError::bad(
                    &self.model,
                    format!("output `{name}`: datatype {other}, expected BOOL, UINT8 or FP32"),
                ))
            }
        }
        let count = t
            .shape
            .iter()
            .try_fold(1usize, |n, d| n.checked_mul(*d))
            .unwrap_or(usize::MAX);
        let values = match &t.raw {
            Some(raw) if raw.len() == count => raw.iter().map(|b| *b != 0).collect(),
            Some(raw) => {
                return Err(ModelError::bad(
                    &self.model,
                    format!(
                        "output `{name}`: {} binary bytes for {count} {} values",
                        raw.len(),
                        t.datatype
                    ),
                ))
            }
            None => t
                .data
                .iter()
                .map(|v| match v {
                    Value::Bool(b) => Some(*b),
                    Value::Number(n) => n.as_f64().map(|x| x != 0.0),
                    _ => None,
                })
                .collect::<Option<Vec<bool>>>()
                .ok_or_else(|| {
                    ModelError::bad(
                        &self.model,
                        format!("output `{name}`: a value is not a boolean or a number"),
                    )
                })?,
        };
        Ok((t.shape.clone(), values))
    }

    /// A BYTES output holding an encoded image.
    pub fn image(&self, name: &str) -> Result<image::DynamicImage, ModelError> {
        image::load_from_memory(&self.bytes(name)?).map_err(|e| {
            ModelError::bad(&self.model, format!("output `{name}`: not an image: {e}"))
        })
    }
}

fn flatten(v: &Value, out: &mut Vec<Value>) {
    match v {
        Value::Array(items) => items.iter().for_each(|i| flatten(i, out)),
        other => out.push(other.clone()),
    }
}

/// PNG bytes of an image.
pub fn png<P: image::PixelWithColorType>(image: &image::ImageBuffer<P, Vec<P::Subpixel>>) -> Vec<u8>
where
    [P::Subpixel]: image::EncodableLayout,
{
    let mut out = Cursor::new(Vec::new());
    // Writing a PNG into memory fails only for an unsupported pixel type, which the bound
    // excludes.
    let _ = image.write_to(&mut out, image::ImageFormat::Png);
    out.into_inner()
}

impl RelativeGeometryModel for RemoteModel {
    fn relative_geometry(&self, image: &RgbImage) -> Result<RelativeGeometry, ModelError> {
        let bytes = png(image);
        let out = self.infer(&[("image", Input::Png(&bytes))], &["depth"])?;
        let depth = out.depth(image.width(), image.height())?;
        let k_normalised = match out.has("intrinsics") {
            false => None,
            true => {
                let (_, v) = out.floats("intrinsics")?;
                Some(crate::k_from_row_major_f64(&v).ok_or_else(|| {
                    ModelError::bad(&self.name, "output `intrinsics`: expected 9 values")
                })?)
            }
        };
        Ok(RelativeGeometry {
            kind: crate::RelativeKind::Depth,
            depth,
            k_normalised,
        })
    }
}

impl MetricDepthModel for RemoteModel {
    fn metric_depth(
        &self,
        image: &RgbImage,
        focal_px: Option<f64>,
    ) -> Result<MetricDepth, ModelError> {
        let bytes = png(image);
        let mut inputs = vec![("image", Input::Png(&bytes))];
        if let Some(f) = focal_px {
            inputs.push((
                "focal_px",
                Input::Fp32 {
                    shape: vec![1],
                    data: vec![f as f32],
                },
            ));
        }
        let out = self.infer(&inputs, &["depth"])?;
        Ok(MetricDepth {
            depth: out.depth(image.width(), image.height())?,
            focal_px,
        })
    }
}

impl SuperResolutionModel for RemoteModel {
    fn factor(&self) -> u32 {
        self.config.factor
    }

    fn upscale(&self, image: &RgbImage) -> Result<RgbImage, ModelError> {
        let bytes = png(image);
        let out = self.infer(&[("image", Input::Png(&bytes))], &["image"])?;
        let up = out.image("image")?.to_rgb8();
        let f = self.config.factor;
        if up.dimensions() != (image.width() * f, image.height() * f) {
            return Err(ModelError::bad(
                &self.name,
                format!(
                    "output `image`: {}x{}, expected {}x{} (factor {f})",
                    up.width(),
                    up.height(),
                    image.width() * f,
                    image.height() * f
                ),
            ));
        }
        Ok(up)
    }
}

impl AmodalCompletionModel for RemoteModel {
    fn complete(&self, crop: &RgbaImage, prompt: &str) -> Result<RgbaImage, ModelError> {
        let bytes = png(crop);
        let out = self.infer(
            &[
                ("image", Input::Png(&bytes)),
                ("prompt", Input::Text(prompt)),
            ],
            &["image"],
        )?;
        let done = out.image("image")?.to_rgba8();
        if done.dimensions() != crop.dimensions() {
            return Err(ModelError::bad(
                &self.name,
                format!(
                    "output `image`: {:?}, expected the crop's {:?}",
                    done.dimensions(),
                    crop.dimensions()
                ),
            ));
        }
        Ok(done)
    }
}

impl ElevationModel for RemoteModel {
    fn elevation_deg(&self, crop: &RgbaImage) -> Result<f64, ModelError> {
        let bytes = png(crop);
        let out = self.infer(&[("image", Input::Png(&bytes))], &["elevation_deg"])?;
        let (_, v) = out.fp32("elevation_deg")?;
        match v.as_slice() {
            [e] if e.is_finite() => Ok(f64::from(*e)),
            _ => Err(ModelError::bad(
                &self.name,
                "output `elevation_deg`: expected one finite number",
            )),
        }
    }
}

impl ImageTo3dModel for RemoteModel {
    fn mesh_glb(&self, crop: &RgbaImage) -> Result<Vec<u8>, ModelError> {
        let bytes = png(crop);
        let out = self.infer(&[("image", Input::Png(&bytes))], &["mesh"])?;
        out.bytes("mesh")
    }
}

impl MatcherModel for RemoteModel {
    fn matches(
        &self,
        query: &RgbImage,
        reference: &RgbImage,
    ) -> Result<Vec<PixelMatch>, ModelError> {
        let (q, r) = (png(query), png(reference));
        let out = self.infer(
            &[("query", Input::Png(&q)), ("reference", Input::Png(&r))],
            &["matches"],
        )?;
        let (shape, v) = out.fp32("matches")?;
        let well_formed = v.is_empty() || (shape.len() == 2 && shape[1] == 4);
        if !well_formed {
            return Err(ModelError::bad(
                &self.name,
                format!("output `matches`: shape {shape:?}, expected [N, 4]"),
            ));
        }
        Ok(v.chunks_exact(4)
            .map(|m| PixelMatch {
                query_px: [f64::from(m[0]), f64::from(m[1])],
                reference_px: [f64::from(m[2]), f64::from(m[3])],
            })
            .collect())
    }
}

impl DetectionModel for RemoteModel {
    fn detect(
        &self,
        image: &RgbImage,
        categories: &[String],
    ) -> Result<Vec<Detection>, ModelError> {
        if categories.is_empty() {
            return Ok(Vec::new());
        }
        let bytes = png(image);
        let out = self.infer(
            &[
                ("image", Input::Png(&bytes)),
                ("categories", Input::Texts(categories)),
            ],
            &["boxes", "scores", "labels"],
        )?;
        let (shape, boxes) = out.floats("boxes")?;
        let n = boxes.len() / 4;
        if !(boxes.is_empty() || (shape.len() == 2 && shape[1] == 4)) {
            return Err(ModelError::bad(
                &self.name,
                format!("output `boxes`: shape {shape:?}, expected [N, 4]"),
            ));
        }
        let (_, scores) = out.floats("scores")?;
        let labels = out.integers("labels")?;
        if scores.len() != n || labels.len() != n {
            return Err(ModelError::bad(
                &self.name,
                format!(
                    "outputs `scores` ({}) and `labels` ({}): expected one per box ({n})",
                    scores.len(),
                    labels.len()
                ),
            ));
        }
        let (w, h) = (f64::from(image.width()), f64::from(image.height()));
        let mut found = Vec::with_capacity(n);
        for ((b, score), label) in boxes.chunks_exact(4).zip(scores).zip(labels) {
            let category = usize::try_from(label)
                .ok()
                .filter(|c| *c < categories.len())
                .ok_or_else(|| {
                    ModelError::bad(
                        &self.name,
                        format!(
                            "output `labels`: {label} is not an index of the {} categories asked for",
                            categories.len()
                        ),
                    )
                })?;
            if !b.iter().chain([&score]).all(|v| v.is_finite()) || b[2] < b[0] || b[3] < b[1] {
                return Err(ModelError::bad(
                    &self.name,
                    format!("output `boxes`: {b:?} (score {score}) is not a box x0, y0, x1, y1"),
                ));
            }
            // Detectors that pad to a square may reach past the image: its part inside.
            let xyxy = [
                b[0].clamp(0.0, w),
                b[1].clamp(0.0, h),
                b[2].clamp(0.0, w),
                b[3].clamp(0.0, h),
            ];
            if xyxy[2] > xyxy[0] && xyxy[3] > xyxy[1] {
                found.push(Detection {
                    xyxy,
                    score: score as f32,
                    category,
                });
            }
        }
        Ok(found)
    }
}

impl SegmentationModel for RemoteModel {
    fn segment_boxes(
        &self,
        image: &RgbImage,
        boxes: &[[f64; 4]],
    ) -> Result<Vec<BoxMask>, ModelError> {
        if boxes.is_empty() {
            return Ok(Vec::new());
        }
        let bytes = png(image);
        let data = boxes.iter().flatten().map(|v| *v as f32).collect();
        let out = self.infer(
            &[
                ("image", Input::Png(&bytes)),
                (
                    "boxes",
                    Input::Fp32 {
                        shape: vec![boxes.len(), 4],
                        data,
                    },
                ),
            ],
            &["masks"],
        )?;
        let (shape, inside) = out.inside("masks")?;
        let (w, h) = (image.width() as usize, image.height() as usize);
        // [N, H, W], or SAM's [N, 1, H, W].
        let core: Vec<usize> = match shape.split_first() {
            Some((n, rest)) => std::iter::once(*n)
                .chain(rest.iter().copied().skip_while(|d| *d == 1))
                .collect(),
            None => Vec::new(),
        };
        if core != [boxes.len(), h, w] {
            return Err(ModelError::bad(
                &self.name,
                format!(
                    "output `masks`: shape {shape:?}, expected [{}, {h}, {w}] (one mask per box at the image's size)",
                    boxes.len()
                ),
            ));
        }
        let scores = match out.has("scores") {
            false => vec![1.0; boxes.len()],
            true => {
                let (_, s) = out.fp32("scores")?;
                if s.len() != boxes.len() {
                    return Err(ModelError::bad(
                        &self.name,
                        format!(
                            "output `scores`: {} values for {} boxes",
                            s.len(),
                            boxes.len()
                        ),
                    ));
                }
                s
            }
        };
        Ok(inside
            .chunks_exact(w * h)
            .zip(scores)
            .map(|(m, score)| BoxMask {
                width: image.width(),
                height: image.height(),
                inside: m.to_vec(),
                score,
            })
            .collect())
    }
}
