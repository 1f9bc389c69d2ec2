//! `la3d synth`: a synthetic COCO-style dataset with known 3D truth.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use la3d_synth::scene::CameraModel;
use la3d_synth::{cameras_from_oracle_json, coco3d_val_cameras, generate, Profile, SynthOptions};

#[derive(Clone, Copy, clap::ValueEnum)]
enum ProfileArg {
    Clean,
    Realistic,
    Hard,
}

#[derive(clap::Args)]
pub struct Args {
    #[arg(long, default_value_t = 20)]
    images: usize,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[arg(long, value_enum, default_value = "clean")]
    profile: ProfileArg,
    /// Output folder (created).
    #[arg(long)]
    out: PathBuf,
    /// Image sizes and intrinsics to draw from, a file shaped like COCO3D's
    /// coco3d_val_oracle2d.json (a list of {width, height, K}); COCO3D val's own 2,010
    /// cameras, embedded, when not given.
    #[arg(long)]
    cameras: Option<PathBuf>,
}

/// A sink for generated files that writes them under `dir`, creating folders.
pub fn write_into(dir: &std::path::Path) -> impl FnMut(&str, Vec<u8>) -> std::io::Result<()> + '_ {
    // The error names the folder it was writing in (the sink's caller names the file).
    let placed = |at: &std::path::Path, e: std::io::Error| {
        std::io::Error::new(e.kind(), format!("{}: {e}", at.display()))
    };
    move |file: &str, bytes: Vec<u8>| {
        let path = dir.join(file);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(|e| placed(parent, e))?;
        }
        std::fs::write(&path, bytes).map_err(|e| placed(&path, e))
    }
}

/// A fixed 640x480 camera, for benchmarks that must not depend on the shared data.
pub fn bench_options(images: usize, seed: u64, profile: Profile) -> SynthOptions {
    SynthOptions {
        images,
        seed,
        profile,
        cameras: vec![la3d_synth::scene::CameraModel {
            width: 640,
            height: 480,
            focal_px: 560.0,
        }],
        errors: None,
    }
}

/// The cameras of `--cameras FILE`, or COCO3D val's embedded table.
pub fn load_cameras(file: Option<&Path>) -> Result<Vec<CameraModel>> {
    let Some(file) = file else {
        return Ok(coco3d_val_cameras());
    };
    let text = std::fs::read(file)
        .with_context(|| format!("reading the camera distribution {}", file.display()))?;
    let value: serde_json::Value =
        serde_json::from_slice(&text).with_context(|| format!("{} is not JSON", file.display()))?;
    let cameras = cameras_from_oracle_json(&value);
    if cameras.is_empty() {
        bail!(
            "{}: no camera in it (expected a list of {{width, height, K}} with positive sizes and focal length)",
            file.display()
        );
    }
    Ok(cameras)
}

pub fn run(args: &Args) -> Result<()> {
    let cameras = load_cameras(args.cameras.as_deref())?;
    let options = SynthOptions {
        images: args.images,
        seed: args.seed,
        profile: match args.profile {
            ProfileArg::Clean => Profile::Clean,
            ProfileArg::Realistic => Profile::Realistic,
            ProfileArg::Hard => Profile::Hard,
        },
        cameras,
        errors: None,
    };
    let out = &args.out;
    let summary = generate(&options, &mut write_into(out))?;
    println!(
        "{} images, {} objects ({} placed objects not visible) written to {} (profile {}, seed {})",
        summary.images,
        summary.objects,
        summary.hidden_objects,
        out.display(),
        options.profile.name(),
        options.seed
    );
    Ok(())
}
