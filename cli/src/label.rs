//! `la3d label`: 3D boxes for a COCO dataset from precomputed model outputs.

use std::path::PathBuf;

use anyhow::{Context, Result};
use la3d_formats::coco::parse_instances;
use la3d_formats::selection::SelectionRules;
use la3d_pipeline::run::label_dataset;
use la3d_pipeline::PipelineConfig;

#[derive(clap::Args)]
pub struct Args {
    /// COCO instances JSON.
    #[arg(long)]
    coco: PathBuf,
    /// The artifacts folder (per image: cam_params.json, depth, objects/...).
    #[arg(long)]
    artifacts: PathBuf,
    /// Where to write the COCO3D labels.
    #[arg(long)]
    out: PathBuf,
    /// Also write the run report (every object without a box, with its reason).
    #[arg(long)]
    report: Option<PathBuf>,
    /// Yaw from the minimum-area footprint instead of the reference's PCA.
    #[arg(long)]
    min_area_yaw: bool,
    /// Align depth with the reference's scikit-learn RANSAC instead of one-point RANSAC.
    #[arg(long)]
    reference_alignment: bool,
}

pub fn run(args: &Args) -> Result<()> {
    let name = args.coco.display().to_string();
    let bytes = std::fs::read(&args.coco).with_context(|| format!("reading {name}"))?;
    let coco = parse_instances(&name, &bytes)?;
    let config = PipelineConfig {
        min_area_yaw: args.min_area_yaw,
        reference_alignment: args.reference_alignment,
        ..Default::default()
    };
    let (labels, report) =
        label_dataset(&coco, &args.artifacts, &SelectionRules::default(), &config);
    std::fs::write(&args.out, serde_json::to_vec(&labels)?)
        .with_context(|| format!("writing {}", args.out.display()))?;
    let mut by_code: std::collections::BTreeMap<&str, usize> = std::collections::BTreeMap::new();
    for u in &report.unlabelled {
        *by_code.entry(u.code.as_str()).or_default() += 1;
    }
    println!(
        "{} images, {} objects, {} selected, {} boxes written to {}",
        report.images,
        report.objects,
        report.selected,
        report.boxes,
        args.out.display()
    );
    for (code, n) in &by_code {
        println!("  no box: {code}: {n}");
    }
    if let Some(path) = &args.report {
        std::fs::write(path, serde_json::to_vec_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
