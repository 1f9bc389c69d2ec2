//! Helpers shared by la3d's tests (a dev-dependency only; it does file I/O so that the
//! library crates need not): unique temporary folders, the reference data in `testdata/`, and
//! synthetic datasets written to disk.

pub mod cuboid;
pub mod kserve;
pub mod otel;
pub mod process;
pub mod s3;
pub mod tls;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use la3d_synth::{cameras_from_oracle_json, generate, Profile, SynthOptions};

/// The repository's reference data (`testdata/`, its sources in `testdata/SOURCES.md`).
pub fn test_data() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../testdata")
}

/// COCO3D val's cameras, the synthetic world's image sizes and intrinsics.
pub fn cameras_file() -> PathBuf {
    test_data().join("coco3d_val_oracle2d.json")
}

/// A new, empty folder under the system's temporary folder, canonical, removed when the guard
/// drops. A failing test keeps it (and says where) so that its files can be read, as does
/// any test when `LA3D_KEEP_TEMP=1`; a passing one leaves nothing behind, since a full run
/// writes gigabytes of datasets and checkpoints and a CI machine's disk is not ours to fill.
pub fn temp_dir(tag: &str) -> TempDir {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos());
    let dir = std::env::temp_dir().join(format!(
        "la3d-{tag}-{}-{}-{nanos}",
        std::process::id(),
        NEXT.fetch_add(1, Ordering::Relaxed)
    ));
    std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    let path = dir
        .canonicalize()
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    TempDir { path }
}

/// A folder from [`temp_dir`]; it derefs to its path.
#[derive(Debug)]
pub struct TempDir {
    path: PathBuf,
}

impl TempDir {
    /// The folder.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl std::ops::Deref for TempDir {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.path
    }
}

impl AsRef<Path> for TempDir {
    fn as_ref(&self) -> &Path {
        &self.path
    }
}

impl AsRef<std::ffi::OsStr> for TempDir {
    fn as_ref(&self) -> &std::ffi::OsStr {
        self.path.as_os_str()
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("kept for the failed test: {}", self.path.display());
        } else if std::env::var_os("LA3D_KEEP_TEMP").is_some_and(|v| v == "1") {
            eprintln!("kept (LA3D_KEEP_TEMP=1): {}", self.path.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
}

/// Writes a synthetic dataset (`la3d synth`'s files) into `dir`.
pub fn synth_into(dir: &Path, images: usize, seed: u64, profile: Profile) {
    synth_with_errors(dir, images, seed, profile, None);
}

/// As `synth_into`, with the simulated models' errors given instead of the profile's.
pub fn synth_with_errors(
    dir: &Path,
    images: usize,
    seed: u64,
    profile: Profile,
    errors: Option<la3d_synth::models::ErrorModel>,
) {
    let path = cameras_file();
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let value: serde_json::Value =
        serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let options = SynthOptions {
        images,
        seed,
        profile,
        cameras: cameras_from_oracle_json(&value),
        errors,
    };
    generate(&options, &mut |name: &str, bytes: Vec<u8>| {
        let p = dir.join(name);
        if let Some(parent) = p.parent() {
            std::fs::create_dir_all(parent)?;
        }
        std::fs::write(p, bytes)
    })
    .unwrap_or_else(|e| panic!("synthetic dataset into {}: {e}", dir.display()));
}

/// Where the tests find ONNX Runtime and the Python packages that build their models.
#[derive(Debug, Clone)]
pub struct OnnxSetup {
    /// ONNX Runtime's shared library.
    pub library: PathBuf,
    /// Tiny models built by `scripts/onnx_test_models.py` (see its list).
    pub models: PathBuf,
}

/// ONNX Runtime for tests: `ORT_DYLIB_PATH`, else what `scripts/setup-onnx` installed under
/// `.cache/onnx-python`; the tiny test models are built once per version of their script,
/// under `target/onnx-test-models/`. Without a
/// runtime the test fails, saying how to get one, unless `LA3D_SKIP_ONNX=1` (then `None`).
pub fn onnx_setup() -> Option<OnnxSetup> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let python = root.join(".cache/onnx-python");
    let library = std::env::var_os("ORT_DYLIB_PATH")
        .map(PathBuf::from)
        .or_else(|| {
            std::fs::read_dir(python.join("onnxruntime/capi"))
                .ok()?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .find(|p| {
                    p.file_name()
                        .is_some_and(|n| n.to_string_lossy().starts_with("libonnxruntime.so."))
                })
        });
    let Some(library) = library else {
        if std::env::var("LA3D_SKIP_ONNX").as_deref() == Ok("1") {
            eprintln!("LA3D_SKIP_ONNX=1: skipping an ONNX Runtime test");
            return None;
        }
        panic!(
            "no ONNX Runtime: run `export ORT_DYLIB_PATH=\"$(scripts/setup-onnx)\"` \
             (scripts/test does), or set LA3D_SKIP_ONNX=1 to skip these tests"
        );
    };
    let models = onnx_test_models(&root, &python);
    Some(OnnxSetup { library, models })
}

/// Builds the test models into `target/onnx-test-models/<hash of the script>/` unless they
/// are there: into a scratch folder first, renamed into place, so concurrent test
/// processes never see half a folder.
fn onnx_test_models(root: &Path, python: &Path) -> PathBuf {
    let script = root.join("scripts/onnx_test_models.py");
    let text = std::fs::read(&script).unwrap_or_else(|e| panic!("{}: {e}", script.display()));
    let hash = text.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3)
    });
    let base = root.join("target/onnx-test-models");
    let models = base.join(format!("{hash:016x}"));
    if models.join("sr_invert.onnx").is_file() {
        return models;
    }
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let scratch = base.join(format!(
        ".building-{}-{}",
        std::process::id(),
        NEXT.fetch_add(1, Ordering::Relaxed)
    ));
    std::fs::create_dir_all(&scratch).unwrap_or_else(|e| panic!("{}: {e}", scratch.display()));
    let out = std::process::Command::new("python3")
        .arg(&script)
        .arg(&scratch)
        .env("PYTHONPATH", python)
        .output()
        .unwrap_or_else(|e| panic!("python3: {e}"));
    assert!(
        out.status.success(),
        "scripts/onnx_test_models.py (PYTHONPATH {}): {}",
        python.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    // Another process may have finished first; its folder is as good as ours.
    if std::fs::rename(&scratch, &models).is_err() {
        std::fs::remove_dir_all(&scratch).ok();
    }
    models
}

/// A synthetic dataset of `images` images with its photos as PNG (lossless: a model
/// server's decoder and la3d's see the same pixels).
pub fn png_dataset(dir: &Path, images: usize, seed: u64) {
    synth_into(dir, images, seed, Profile::Realistic);
    let path = dir.join("instances.json");
    let read = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut coco: serde_json::Value =
        serde_json::from_slice(&read).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    for image in coco["images"].as_array_mut().into_iter().flatten() {
        let name = image["file_name"].as_str().unwrap_or_default().to_string();
        let png = Path::new(&name).with_extension("png");
        let jpg = dir.join("images").join(&name);
        let decoded = image::open(&jpg).unwrap_or_else(|e| panic!("{}: {e}", jpg.display()));
        decoded
            .save(dir.join("images").join(&png))
            .unwrap_or_else(|e| panic!("{}: {e}", png.display()));
        let _ = std::fs::remove_file(&jpg);
        image["file_name"] = serde_json::Value::String(png.display().to_string());
    }
    let text = serde_json::to_vec(&coco).unwrap_or_default();
    std::fs::write(&path, text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
}

/// Polls `ready` every 20 ms until it holds; fails the test naming `what` after `timeout`
/// (a hang detector: tests wait on the event itself, never for a fixed time).
pub async fn wait_for<F, Fut>(what: &str, timeout: std::time::Duration, mut ready: F)
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    let started = std::time::Instant::now();
    while !ready().await {
        assert!(started.elapsed() < timeout, "timed out waiting for {what}");
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
}

/// An export without its boxes' stage times, which differ run to run: two runs' exports
/// compare equal when their boxes are.
pub fn without_timings(mut labels: serde_json::Value) -> serde_json::Value {
    for a in labels["annotations"].as_array_mut().into_iter().flatten() {
        if let Some(d) = a["diagnostics"].as_object_mut() {
            d.remove("stage_ms");
        }
    }
    labels
}
