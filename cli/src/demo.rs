//! `la3d demo`: the whole job on a synthetic dataset, in one command: generate it, label
//! it with the embedded service, score the labels against the world's truth, and print
//! the quality table.

use std::path::PathBuf;

use anyhow::Result;

#[derive(clap::Args)]
pub struct Args {
    #[arg(long, default_value_t = 30)]
    images: usize,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[arg(long, default_value = "realistic")]
    profile: String,
    /// Where the dataset, labels and scores go (created).
    #[arg(long, default_value = "la3d-demo")]
    out: PathBuf,
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Images per profile of the quality table (0 skips it).
    #[arg(long, default_value_t = 40)]
    quality_images: usize,
    /// Image sizes and intrinsics to draw from (as `la3d synth --cameras`); COCO3D val's
    /// embedded cameras when not given.
    #[arg(long)]
    cameras: Option<PathBuf>,
}

pub fn run(args: &Args) -> Result<()> {
    let data = args.out.join("data");
    let labels = args.out.join("labels.json");
    let path = |p: &PathBuf| p.display().to_string();
    let cameras: Vec<String> = args
        .cameras
        .iter()
        .flat_map(|file| ["--cameras".to_string(), path(file)])
        .collect();
    let steps: Vec<Vec<String>> = vec![
        vec![
            "synth".into(),
            "--images".into(),
            args.images.to_string(),
            "--seed".into(),
            args.seed.to_string(),
            "--profile".into(),
            args.profile.clone(),
            "--out".into(),
            path(&data),
        ]
        .into_iter()
        .chain(cameras.iter().cloned())
        .collect(),
        vec![
            "label".into(),
            "--coco".into(),
            path(&data.join("instances.json")),
            "--images".into(),
            path(&data.join("images")),
            "--artifacts".into(),
            path(&data.join("artifacts")),
            "--out".into(),
            path(&labels),
            "--report".into(),
            path(&args.out.join("unlabelled.json")),
            "--workers".into(),
            args.workers.to_string(),
        ],
        vec![
            "eval".into(),
            "--gt".into(),
            path(&data.join("coco3d_gt.json")),
            "--pred".into(),
            path(&labels),
            "--relative".into(),
            "--json".into(),
            path(&args.out.join("eval.json")),
        ],
    ];
    let mut all = steps;
    if args.quality_images > 0 {
        all.push(
            vec![
                "quality".into(),
                "--images".into(),
                args.quality_images.to_string(),
                "--seed".into(),
                args.seed.to_string(),
            ]
            .into_iter()
            .chain(cameras)
            .collect(),
        );
    }
    for step in all {
        println!("\n$ la3d {}", step.join(" "));
        crate::dispatch(std::iter::once("la3d".to_string()).chain(step))?;
    }
    Ok(())
}
