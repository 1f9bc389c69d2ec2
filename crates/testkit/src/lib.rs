//! Helpers shared by la3d's tests (a dev-dependency only; it does file I/O so that the
//! library crates need not): unique temporary folders, the shared reference data, and
//! synthetic datasets written to disk.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use la3d_synth::{cameras_from_oracle_json, generate, Profile, SynthOptions};

/// `../shared/data` beside the repository.
pub fn shared_data() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data")
}

/// COCO3D val's cameras, the synthetic world's image sizes and intrinsics.
pub fn cameras_file() -> PathBuf {
    shared_data().join("coco3d_val_oracle2d.json")
}

/// A new, empty folder under the system's temporary folder, canonical.
pub fn temp_dir(tag: &str) -> PathBuf {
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
    dir.canonicalize()
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
}

/// Writes a synthetic dataset (`la3d synth`'s files) into `dir`.
pub fn synth_into(dir: &Path, images: usize, seed: u64, profile: Profile) {
    let path = cameras_file();
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let value: serde_json::Value =
        serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let options = SynthOptions {
        images,
        seed,
        profile,
        cameras: cameras_from_oracle_json(&value),
    };
    generate(&options, &mut |name: &str, bytes: Vec<u8>| {
        let p = dir.join(name);
        if let Some(parent) = p.parent() {
            std::fs::create_dir_all(parent).map_err(|e| e.to_string())?;
        }
        std::fs::write(p, bytes).map_err(|e| e.to_string())
    })
    .unwrap_or_else(|e| panic!("synthetic dataset into {}: {e}", dir.display()));
}
