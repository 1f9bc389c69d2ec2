//! `la3d eval`: AP3D / AR3D of predictions against COCO3D ground truth.

use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, Result};
use la3d_eval::join::{disagreements, rejoin, unmatched, CategoryJoin, ImageJoin, Unmatched};
use la3d_eval::omni3d::{evaluate_3d, format_table, CategorySet, Options};
use la3d_formats::coco3d::{parse_coco3d, parse_predictions};

#[derive(Clone, Copy, clap::ValueEnum)]
enum Categories {
    All,
    Coco3d,
}

#[derive(clap::Args)]
pub struct Args {
    /// Ground truth: an Omni3D / COCO3D JSON file.
    #[arg(long)]
    gt: PathBuf,
    /// Predictions: an Omni3D prediction list or a COCO3D file (score from `score`, else 1).
    #[arg(long)]
    pred: PathBuf,
    /// Also score the layout up to one global scale per image (LabelAny3D's relative AP).
    #[arg(long)]
    relative: bool,
    /// The relative metric's scale scan steps by this (the authors' code: 0.1), from the
    /// step to 3.5; between 0.001 and 1.
    #[arg(long, default_value_t = 0.1, value_parser = scale_step)]
    relative_scale_step: f64,
    /// `coco3d`: the 70 categories of COCO3D's evaluation.
    #[arg(long, value_enum, default_value = "all")]
    categories: Categories,
    /// Write the summary and the per-category table as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write one JSON line per ground-truth box with its best prediction.
    #[arg(long)]
    per_object: Option<PathBuf>,
    /// Join prediction images to ground-truth images by `id` (default) or by the
    /// `coco_image_id` both files' images carry (la3d's output against a COCO-numbered
    /// truth, or the other way round).
    #[arg(long, value_enum, default_value = "id")]
    match_images: MatchImages,
    /// Join categories by `id` (default) or by `name` (a COCO3D prediction file whose
    /// category ids are another numbering).
    #[arg(long, value_enum, default_value = "id")]
    match_categories: MatchCategories,
    /// The ground truth's 2D box the height rule measures and the relative metric pairs
    /// by: `truncated` (Omni3D's configured protocol, `TRUNC_2D_BOXES`: bbox2D_trunc, and
    /// the authors' pairing) or `projected` (la3d's earlier rule: bbox2D_proj for the
    /// height, bbox2D_tight for pairing).
    #[arg(long, value_enum, default_value = "truncated")]
    gt_box_2d: GtBox2d,
}

#[derive(Clone, Copy, PartialEq, clap::ValueEnum)]
enum GtBox2d {
    Truncated,
    Projected,
}

#[derive(Clone, Copy, PartialEq, clap::ValueEnum)]
enum MatchImages {
    Id,
    CocoImageId,
}

#[derive(Clone, Copy, PartialEq, clap::ValueEnum)]
enum MatchCategories {
    Id,
    Name,
}

fn scale_step(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(step) if (0.001..=1.0).contains(&step) => Ok(step),
        Ok(step) => Err(format!("{step} is not between 0.001 and 1")),
        Err(e) => Err(e.to_string()),
    }
}

fn read(path: &PathBuf) -> Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("reading {}", path.display()))
}

pub fn run(args: &Args) -> Result<()> {
    let gt_name = args.gt.display().to_string();
    let gt = parse_coco3d(&gt_name, &read(&args.gt)?)?;
    let mut pred = parse_predictions(&args.pred.display().to_string(), &read(&args.pred)?)?;
    let images = match args.match_images {
        MatchImages::Id => ImageJoin::Id,
        MatchImages::CocoImageId => ImageJoin::CocoImageId,
    };
    let categories = match args.match_categories {
        MatchCategories::Id => CategoryJoin::Id,
        MatchCategories::Name => CategoryJoin::Name,
    };
    rejoin(&gt, &mut pred, images, categories).with_context(|| {
        format!(
            "{} against {gt_name} (--match-images, --match-categories)",
            args.pred.display()
        )
    })?;
    let Unmatched {
        predictions: total,
        no_image,
        no_category,
        ..
    } = unmatched(&gt, &pred);
    if no_image > 0 || no_category > 0 {
        eprintln!(
            "warning: {}: of {total} predictions, {no_image} name an image and {no_category} a \
             category that {gt_name} does not have; they can match nothing (join by \
             --match-images coco-image-id or --match-categories name when the files number \
             them differently)",
            args.pred.display()
        );
    }

    let disagreements = disagreements(&gt);
    if !disagreements.is_empty() {
        eprintln!(
            "warning: {gt_name}: {} fields of {} annotations disagree with their corners (first: annotation {} {} off by {:.4}); the corners are used",
            disagreements.len(),
            gt.annotations.len(),
            disagreements[0].annotation_id,
            disagreements[0].field,
            disagreements[0].difference
        );
    }

    let options = Options {
        categories: match args.categories {
            Categories::All => CategorySet::All,
            Categories::Coco3d => CategorySet::Coco3d,
        },
        relative: args.relative,
        relative_scale_step: args.relative_scale_step,
        rules: la3d_eval::omni3d::IgnoreRules {
            box_2d: match args.gt_box_2d {
                GtBox2d::Truncated => la3d_eval::omni3d::GroundTruthBox2d::Truncated,
                GtBox2d::Projected => la3d_eval::omni3d::GroundTruthBox2d::Projected,
            },
            ..Default::default()
        },
    };
    let (report, per_object) = evaluate_3d(&gt, &pred, &options);
    print!("{}", format_table(&report));
    println!(
        "{} ground-truth boxes ({} ignored), {} predictions",
        report.ground_truth, report.ground_truth_ignored, report.predictions
    );
    if let Some(path) = &args.json {
        let mut value = serde_json::to_value(&report)?;
        value["disagreements"] = serde_json::to_value(&disagreements)?;
        value["unmatched_predictions"] = serde_json::json!({
            "predictions": total, "no_image": no_image, "no_category": no_category,
        });
        std::fs::write(path, serde_json::to_string_pretty(&value)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = &args.per_object {
        let file =
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut w = std::io::BufWriter::new(file);
        for o in &per_object {
            serde_json::to_writer(&mut w, o)?;
            w.write_all(b"\n")?;
        }
        w.flush()
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
