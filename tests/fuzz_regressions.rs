//! Every input the fuzz targets keep (`fuzz/seeds/` and the crashers found in
//! `fuzz/regressions/`, both committed, and the corpus a local `scripts/fuzz` run grew in
//! `fuzz/corpus/`, out of git, where there is one) run through the same
//! parsers on the stable toolchain, so that a fixed crash stays fixed in CI
//! (`scripts/fuzz` runs the targets themselves, on nightly).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::{Path, PathBuf};

/// The fuzz targets' own functions.
#[path = "../fuzz/src/lib.rs"]
mod targets;

fn inputs(target: &str) -> Vec<(PathBuf, Vec<u8>)> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz");
    let mut found = Vec::new();
    for kind in ["seeds", "corpus", "regressions"] {
        let dir = root.join(kind).join(target);
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        for e in entries.flatten() {
            let bytes = std::fs::read(e.path()).unwrap();
            found.push((e.path(), bytes));
        }
    }
    found
}

fn run(target: &str, parse: impl Fn(&[u8])) -> usize {
    let all = inputs(target);
    for (path, bytes) in &all {
        let caught = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| parse(bytes)));
        assert!(caught.is_ok(), "{target}: {} panicked", path.display());
    }
    all.len()
}

#[test]
fn every_kept_fuzz_input_parses_without_a_panic() {
    let total: usize = targets::TARGETS
        .iter()
        .map(|(name, parse)| run(name, parse))
        .sum();
    assert!(total >= 16, "only {total} kept inputs found");
}
