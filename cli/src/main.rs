//! `la3d`: one binary, one subcommand per job.

mod bench;
mod eval;
mod label;
mod pnp_trials;
mod quality;
mod render;
mod synth;

use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "la3d",
    version,
    about = "3D bounding boxes for objects in ordinary photos"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Measure the geometry core (IoU, PnP, rasteriser, scale fit) and compare with targets.
    Bench(bench::Args),
    /// 3D boxes for a COCO dataset from precomputed model outputs (the artifacts layout).
    Label(label::Args),
    /// Score 3D box predictions against COCO3D ground truth (AP3D, AR3D, relative layout).
    Eval(eval::Args),
    /// Write seeded PnP trials and la3d's answers as JSON, for comparison with other solvers.
    PnpTrials(pnp_trials::Args),
    /// Generate a synthetic COCO-style dataset with known 3D truth.
    Synth(synth::Args),
    /// Draw 3D labels: box overlays, top-down views, PLY scenes.
    Render(render::Args),
    /// The label-quality table of the pipeline on the synthetic world.
    Quality(quality::Args),
}

fn main() -> Result<()> {
    match Cli::parse().command {
        Command::Bench(args) => bench::run(&args),
        Command::Eval(args) => eval::run(&args),
        Command::Label(args) => label::run(&args),
        Command::PnpTrials(args) => pnp_trials::run(&args),
        Command::Synth(args) => synth::run(&args),
        Command::Render(args) => render::run(&args),
        Command::Quality(args) => quality::run(&args),
    }
}
