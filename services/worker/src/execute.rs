//! One leased job, run to its result: the pipeline's scene or object stage on the
//! dataset's models and artifacts, or nothing at all for the queue benchmark's no-op jobs.

use std::collections::{BTreeMap, HashMap};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

use la3d_api::{ErrorDetail, JobKind, JobSuccess, LeasedJob};
use la3d_models::{ModelCatalogue, Models, ModelsConfig};
use la3d_pipeline::jobs::{
    coco3d_image, load_scene, object_inputs, run_object, run_scene, scene_inputs, DatasetSpec,
    DepthSource, ObjectOutcome, ObjectPayload, ObjectTask, ScenePayload, SceneResult, Sources,
};

fn permanent(code: &str, message: String) -> ErrorDetail {
    ErrorDetail::permanent(code, message)
}

fn decode<T: serde::de::DeserializeOwned>(
    job: &LeasedJob,
    what: &str,
    v: &serde_json::Value,
) -> Result<T, ErrorDetail> {
    serde_json::from_value(v.clone())
        .map_err(|e| permanent("bad_job", format!("job {}: {what}: {e}", job.id)))
}

fn encode<T: serde::Serialize>(v: &T) -> Result<serde_json::Value, ErrorDetail> {
    serde_json::to_value(v).map_err(|e| permanent("internal", e.to_string()))
}

/// A models configuration's loaded backends (ONNX sessions, HTTP clients), kept for the
/// process's life so that a model file is read once, not once per job.
fn loaded(config: &ModelsConfig) -> Result<Models, la3d_models::ModelError> {
    static LOADED: OnceLock<Mutex<HashMap<String, Models>>> = OnceLock::new();
    let key = serde_json::to_string(config).map_err(|e| la3d_models::ModelError::Config {
        model: "models".into(),
        message: e.to_string(),
    })?;
    let cache = LOADED.get_or_init(Default::default);
    if let Some(m) = cache.lock().ok().and_then(|c| c.get(&key).cloned()) {
        return Ok(m);
    }
    let m = Models::load(config)?;
    if let Ok(mut c) = cache.lock() {
        c.insert(key, m.clone());
    }
    Ok(m)
}

/// The loaded backends of a models configuration (shared with this process's jobs).
pub fn models_for(config: &ModelsConfig) -> Result<Models, la3d_models::ModelError> {
    loaded(config)
}

/// Loads and checks every configuration of the catalogue (each model's file, inputs,
/// outputs and servers' addresses) before any job runs, so that a wrong models file stops
/// a worker at start, naming the configuration, the section and the model, instead of
/// failing every job.
pub fn preload(catalogue: &ModelCatalogue) -> Result<(), PreloadError> {
    for name in catalogue.names() {
        let config = catalogue.resolve(Some(name))?;
        loaded(&config).map_err(|source| PreloadError::Load {
            name: name.to_string(),
            source,
        })?;
    }
    Ok(())
}

/// A models configuration of the worker's catalogue that does not load.
#[derive(Debug, thiserror::Error)]
pub enum PreloadError {
    #[error(transparent)]
    Config(#[from] la3d_models::config::ConfigError),
    #[error("models configuration {name:?}: {source}")]
    Load {
        name: String,
        #[source]
        source: la3d_models::ModelError,
    },
}

/// Where the dataset's inputs are and what serves its models: the configuration the
/// dataset names, from this worker's own catalogue.
fn sources(
    job: &LeasedJob,
    spec: &DatasetSpec,
    catalogue: &ModelCatalogue,
) -> Result<Sources, ErrorDetail> {
    let config = catalogue.resolve(spec.models.as_deref()).map_err(|e| {
        permanent(
            "unknown_models",
            format!("job {}: this worker's --models: {e}", job.id),
        )
    })?;
    let models = loaded(&config).map_err(|e| {
        ErrorDetail::new(
            "model_error",
            format!("job {}: loading the models: {e}", job.id),
            e.is_transient(),
        )
    })?;
    Ok(Sources {
        artifacts: spec.artifacts.as_deref().map(Into::into),
        images: Some(spec.images.clone().into()),
        scene_cache: spec.scene_cache.as_deref().map(Into::into),
        models,
    })
}

/// Set when the job's result is no longer wanted (its dataset cancelled, its lease lost,
/// its time up): the work stops at the next point it looks.
pub type StopFlag = std::sync::Arc<AtomicBool>;

fn stopped(job: &LeasedJob, stop: &AtomicBool) -> Result<(), ErrorDetail> {
    if stop.load(Ordering::Relaxed) {
        return Err(ErrorDetail::transient(
            "stopped",
            format!("job {}: stopped before it finished", job.id),
        ));
    }
    Ok(())
}

/// Where the scenes of each dataset this process ran found their depth: the next scene's
/// files are fetched ahead by it (an aligned depth map, or relative and metric depth).
fn depth_sources() -> &'static Mutex<HashMap<i64, DepthSource>> {
    static SEEN: OnceLock<Mutex<HashMap<i64, DepthSource>>> = OnceLock::new();
    SEEN.get_or_init(Default::default)
}

fn seen_depth(dataset: i64) -> Option<DepthSource> {
    depth_sources()
        .lock()
        .ok()
        .and_then(|seen| seen.get(&dataset).copied())
}

/// The job's dataset settings, read in place (the job keeps its copy).
fn spec_of(job: &LeasedJob) -> Option<DatasetSpec> {
    serde::Deserialize::deserialize(&job.dataset_spec).ok()
}

/// Whether the job's dataset reads an object store (its images, artifacts or scene cache in
/// a bucket). Decodes the dataset's settings only: no models are loaded.
pub fn reads_object_store(job: &LeasedJob) -> bool {
    spec_of(job).is_some_and(|spec| {
        [
            Some(&spec.images),
            spec.artifacts.as_ref(),
            spec.scene_cache.as_ref(),
        ]
        .into_iter()
        .flatten()
        .any(|p| la3d_pipeline::artifacts::object_url(std::path::Path::new(p)).is_some())
    })
}

/// The object-store files a job reads first (none for local files, a no-op, or a job whose
/// payload does not decode: running it names what is wrong). A worker fetches them at
/// once, before the job runs and while the jobs ahead of it run.
pub fn inputs(job: &LeasedJob, catalogue: &ModelCatalogue) -> Vec<std::path::PathBuf> {
    let all = || -> Option<Vec<std::path::PathBuf>> {
        let spec = spec_of(job)?;
        let sources = sources(job, &spec, catalogue).ok()?;
        Some(match job.kind {
            JobKind::Noop => Vec::new(),
            JobKind::Scene => {
                let payload: ScenePayload = serde_json::from_value(job.payload.clone()).ok()?;
                scene_inputs(&sources, &payload.image, seen_depth(job.dataset))
            }
            JobKind::Object => {
                let payload: ObjectPayload = serde_json::from_value(job.payload.clone()).ok()?;
                let scene: SceneResult = serde_json::from_value(job.scene.clone()?).ok()?;
                object_inputs(
                    &sources,
                    &payload.image,
                    payload.annotation.id,
                    &scene.summary,
                )
            }
        })
    };
    let mut paths = all().unwrap_or_default();
    paths.retain(|p| la3d_pipeline::artifacts::object_url(p).is_some());
    paths
}

pub fn execute(
    job: &LeasedJob,
    catalogue: &ModelCatalogue,
    stop: &AtomicBool,
) -> Result<JobSuccess, ErrorDetail> {
    let started = Instant::now();
    stopped(job, stop)?;
    match job.kind {
        JobKind::Noop => {
            // A no-op may be told to take a while: how queue behaviour around long jobs
            // (heartbeats, cancel, drain, time limits) is tested without a slow model.
            // `sleep_ms` looks at the stop flag as a stage does; `busy_ms` does not, as a
            // stage deep in one long computation.
            if let Some(ms) = job.payload.get("sleep_ms").and_then(|v| v.as_u64()) {
                let until = started + Duration::from_millis(ms);
                while Instant::now() < until {
                    stopped(job, stop)?;
                    std::thread::sleep(Duration::from_millis(10).min(until - Instant::now()));
                }
            }
            if let Some(ms) = job.payload.get("busy_ms").and_then(|v| v.as_u64()) {
                std::thread::sleep(Duration::from_millis(ms));
            }
            Ok(JobSuccess::ok())
        }
        JobKind::Scene => {
            let spec: DatasetSpec = decode(job, "dataset spec", &job.dataset_spec)?;
            let payload: ScenePayload = decode(job, "payload", &job.payload)?;
            let sources = sources(job, &spec, catalogue)?;
            stopped(job, stop)?;
            let (scene, summary) = run_scene(&sources, &payload.image, &spec.pipeline)?;
            if let Ok(mut seen) = depth_sources().lock() {
                seen.insert(job.dataset, summary.depth_source);
            }
            let result = SceneResult {
                image: coco3d_image(payload.position, &payload.image, &scene.camera),
                summary,
            };
            Ok(JobSuccess {
                outcome: "ok".into(),
                result: encode(&result)?,
                score: None,
                stage_ms: BTreeMap::from([(
                    "scene".to_string(),
                    started.elapsed().as_secs_f64() * 1e3,
                )]),
            })
        }
        JobKind::Object => {
            let spec: DatasetSpec = decode(job, "dataset spec", &job.dataset_spec)?;
            let payload: ObjectPayload = decode(job, "payload", &job.payload)?;
            let scene_result: SceneResult = decode(
                job,
                "scene result",
                job.scene.as_ref().unwrap_or(&serde_json::Value::Null),
            )?;
            let sources = sources(job, &spec, catalogue)?;
            stopped(job, stop)?;
            let scene = load_scene(&sources, &payload.image, &scene_result.summary)?;
            stopped(job, stop)?;
            let image = coco3d_image(payload.position, &payload.image, &scene.camera);
            let task = ObjectTask {
                image: &payload.image,
                coco3d_image: &image,
                annotation: &payload.annotation,
                category_name: &payload.category_name,
                visibility: payload.visibility,
            };
            let outcome = run_object(&sources, &scene, &task, &spec.selection, &spec.pipeline)?;
            let mut stage_ms =
                BTreeMap::from([("object".to_string(), started.elapsed().as_secs_f64() * 1e3)]);
            let score = match &outcome {
                ObjectOutcome::Labelled { annotation } => annotation.score,
                ObjectOutcome::Unlabelled { .. } => None,
            };
            let code = match &outcome {
                ObjectOutcome::Labelled { annotation } => {
                    let times = annotation
                        .diagnostics
                        .as_ref()
                        .and_then(|d| d.get("stage_ms"))
                        .and_then(|t| t.as_object());
                    for (stage, ms) in times.into_iter().flatten() {
                        if let Some(ms) = ms.as_f64() {
                            stage_ms.insert(format!("object.{stage}"), ms);
                        }
                    }
                    "box".to_string()
                }
                ObjectOutcome::Unlabelled { code, .. } => code.clone(),
            };
            Ok(JobSuccess {
                outcome: code,
                result: encode(&outcome)?,
                stage_ms,
                score,
            })
        }
    }
}
