//! `la3d pnp-trials`: seeded PnP trials with la3d's answers and timings, as JSON, so that
//! other solvers (OpenCV's `solvePnPRansac` in `scripts/bench-pnp-opencv`) run on exactly
//! the same inputs.

use std::time::Instant;

use anyhow::{Context, Result};
use la3d_geometry::pnp::{solve_pnp_ransac, PnpRansacConfig};
use la3d_geometry::scenarios::{pnp_trial, pose_errors, PnpRegime};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

#[derive(Clone, Copy, clap::ValueEnum)]
enum Regime {
    Opencv,
    SmallFar,
}

#[derive(clap::Args)]
pub struct Args {
    #[arg(long, value_enum)]
    regime: Regime,
    #[arg(long, default_value_t = 1000)]
    trials: usize,
    #[arg(long, default_value_t = 7)]
    seed: u64,
    #[arg(long)]
    out: std::path::PathBuf,
}

#[derive(Serialize)]
struct Pose {
    /// Row-major rotation `cam_from_obj`.
    r: [[f64; 3]; 3],
    t: [f64; 3],
}

#[derive(Serialize)]
struct Trial {
    points_in_obj: Vec<[f64; 3]>,
    pixels: Vec<[f64; 2]>,
    truth: Pose,
    la3d: Option<Pose>,
    la3d_seconds: f64,
    la3d_rotation_error_deg: Option<f64>,
    la3d_translation_error_rel: Option<f64>,
}

#[derive(Serialize)]
struct Output {
    regime: &'static str,
    seed: u64,
    k: [[f64; 3]; 3],
    reprojection_threshold_px: f64,
    iterations: usize,
    confidence: f64,
    max_rotation_error_deg: f64,
    max_translation_error_rel: f64,
    trials: Vec<Trial>,
}

fn pose(p: &la3d_geometry::Rigid3) -> Pose {
    let m = p.rotation.matrix();
    Pose {
        r: [0, 1, 2].map(|i| [m[(i, 0)], m[(i, 1)], m[(i, 2)]]),
        t: [p.translation.x, p.translation.y, p.translation.z],
    }
}

pub fn run(args: &Args) -> Result<()> {
    let regime = match args.regime {
        Regime::Opencv => PnpRegime::OpenCv,
        Regime::SmallFar => PnpRegime::SmallFar,
    };
    let (max_deg, max_rel, _) = regime.acceptance();
    let config = PnpRansacConfig::default();
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let mut trials = Vec::with_capacity(args.trials);
    let mut k = [[0.0; 3]; 3];
    for i in 0..args.trials {
        let t = pnp_trial(regime, &mut rng);
        k = t.camera.k_rows();
        let c = PnpRansacConfig {
            seed: args.seed ^ i as u64,
            ..config
        };
        let start = Instant::now();
        let solution = solve_pnp_ransac(&t.points_in_obj, &t.pixels, &t.camera, &c).ok();
        let seconds = start.elapsed().as_secs_f64();
        let errors = solution
            .as_ref()
            .map(|s| pose_errors(&s.cam_from_obj, &t.cam_from_obj));
        trials.push(Trial {
            points_in_obj: t.points_in_obj.iter().map(|p| [p.x, p.y, p.z]).collect(),
            pixels: t.pixels.iter().map(|p| [p.x, p.y]).collect(),
            truth: pose(&t.cam_from_obj),
            la3d: solution.as_ref().map(|s| pose(&s.cam_from_obj)),
            la3d_seconds: seconds,
            la3d_rotation_error_deg: errors.map(|e| e.0),
            la3d_translation_error_rel: errors.map(|e| e.1),
        });
    }
    let ok = trials
        .iter()
        .filter(|t| {
            matches!((t.la3d_rotation_error_deg, t.la3d_translation_error_rel), (Some(r), Some(e)) if r < max_deg && e < max_rel)
        })
        .count();
    let out = Output {
        regime: regime.name(),
        seed: args.seed,
        k,
        reprojection_threshold_px: config.reprojection_threshold_px,
        iterations: config.max_iterations,
        confidence: config.confidence,
        max_rotation_error_deg: max_deg,
        max_translation_error_rel: max_rel,
        trials,
    };
    let file = std::fs::File::create(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    serde_json::to_writer(std::io::BufWriter::new(file), &out)
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!(
        "{} trials of the {} regime (seed {}) written to {}; la3d within limits in {ok}",
        args.trials,
        regime.name(),
        args.seed,
        args.out.display()
    );
    Ok(())
}
