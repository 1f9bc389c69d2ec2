//! Helpers shared by the synthetic-world tests.
#![allow(dead_code)]

use std::collections::BTreeMap;

use la3d_synth::scene::CameraModel;
use la3d_synth::{cameras_from_oracle_json, generate, Profile, SynthOptions};

/// COCO3D val's 2,010 cameras from the repository's reference data (`testdata/`).
pub fn cameras() -> Vec<CameraModel> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../testdata/coco3d_val_oracle2d.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let c = cameras_from_oracle_json(&serde_json::from_str(&text).unwrap());
    assert_eq!(c.len(), 2010);
    c
}

pub fn options(images: usize, seed: u64, profile: Profile) -> SynthOptions {
    SynthOptions {
        images,
        seed,
        profile,
        cameras: cameras(),
        errors: None,
    }
}

/// Every generated file, by path, in memory.
pub fn run(images: usize, seed: u64, profile: Profile) -> BTreeMap<String, Vec<u8>> {
    let mut files = BTreeMap::new();
    generate(
        &options(images, seed, profile),
        &mut |name: &str, bytes: Vec<u8>| {
            files.insert(name.to_string(), bytes);
            Ok(())
        },
    )
    .unwrap();
    files
}
