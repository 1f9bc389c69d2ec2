//! `la3d score-study`: how well each box's score orders boxes by their true quality, the
//! order the review hands images to people in. On la3d's three synthetic profiles and on
//! worlds whose error parameters are drawn outside them (seeded), it labels each world,
//! gives every box its true 3D IoU (Omni3D's matching against the world's truth; 0 for a
//! box that matches none) and reports the Spearman correlation of score and IoU and the
//! share of the bad boxes (IoU < 0.25) that the lowest-scored fifth holds (random order:
//! 20 %).

use std::path::PathBuf;

use std::io::Write;

use anyhow::{Context, Result};
use la3d_eval::omni3d::{evaluate_3d, Options};
use la3d_formats::coco3d::Predictions;
use la3d_formats::selection::SelectionRules;
use la3d_pipeline::run::label_dataset;
use la3d_pipeline::PipelineConfig;
use la3d_synth::models::ErrorModel;
use la3d_synth::{Profile, SynthOptions};
use rand::{Rng, SeedableRng};

#[derive(clap::Args)]
pub struct Args {
    /// Images per world.
    #[arg(long, default_value_t = 60)]
    images: usize,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Worlds drawn outside the profiles.
    #[arg(long, default_value_t = 3)]
    outside: usize,
    /// Where the worlds are written (default: a folder in the system's temporary folder).
    #[arg(long)]
    work: Option<PathBuf>,
    /// Image sizes and intrinsics to draw from (see `la3d synth`).
    #[arg(long)]
    cameras: Option<PathBuf>,
    /// Also write every box as a JSON line (world, image, category, score, diagnostics,
    /// true and relative IoU) to this file, for studying other scores.
    #[arg(long)]
    dump: Option<PathBuf>,
}

/// IoU under which a box counts as bad.
pub const BAD_IOU: f64 = 0.25;

/// An error model beyond the hard profile on every axis the issue names (warp, noise,
/// focal, outliers) and on the mesh and scale errors beside them.
fn drawn_outside(rng: &mut impl Rng) -> ErrorModel {
    ErrorModel {
        relative_warp: rng.gen_range(0.08..0.16),
        relative_noise: rng.gen_range(0.03..0.06),
        metric_noise: rng.gen_range(0.12..0.20),
        metric_scale_error: rng.gen_range(0.35..0.50),
        focal_error: rng.gen_range(0.12..0.25),
        outlier_fraction: rng.gen_range(0.55..0.70),
        match_noise_px: rng.gen_range(3.5..6.0),
        axis_stretch: rng.gen_range(0.22..0.35),
        vertex_noise: rng.gen_range(0.025..0.04),
        elevation_noise_deg: rng.gen_range(12.0..20.0),
        ..ErrorModel::of(Profile::Hard)
    }
}

/// Ranks with ties given their mean rank.
fn ranks(v: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut out = vec![0.0; v.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && v[order[j + 1]] == v[order[i]] {
            j += 1;
        }
        let mean = (i + j) as f64 / 2.0;
        for &k in &order[i..=j] {
            out[k] = mean;
        }
        i = j + 1;
    }
    out
}

/// Spearman's rank correlation (Pearson's on tie-averaged ranks).
pub fn spearman(a: &[f64], b: &[f64]) -> f64 {
    let (ra, rb) = (ranks(a), ranks(b));
    let n = ra.len() as f64;
    let (ma, mb) = (ra.iter().sum::<f64>() / n, rb.iter().sum::<f64>() / n);
    let (mut num, mut da, mut db) = (0.0, 0.0, 0.0);
    for (x, y) in ra.iter().zip(&rb) {
        num += (x - ma) * (y - mb);
        da += (x - ma) * (x - ma);
        db += (y - mb) * (y - mb);
    }
    num / (da * db).sqrt()
}

/// The largest share of the bad boxes a fifth of all boxes can hold (1 unless more than a
/// fifth of the boxes are bad).
pub fn first_fifth_ceiling(ious: &[f64]) -> f64 {
    let bad = ious.iter().filter(|i| **i < BAD_IOU).count();
    (ious.len().div_ceil(5) as f64 / bad.max(1) as f64).min(1.0)
}

/// The share of the bad boxes among the lowest-scored fifth (the first a person sees).
pub fn first_fifth_share(scores: &[f64], ious: &[f64]) -> f64 {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[a].total_cmp(&scores[b]));
    let fifth = scores.len().div_ceil(5);
    let bad = ious.iter().filter(|i| **i < BAD_IOU).count();
    let early = order[..fifth]
        .iter()
        .filter(|&&i| ious[i] < BAD_IOU)
        .count();
    if bad == 0 {
        f64::NAN
    } else {
        early as f64 / bad as f64
    }
}

pub fn run(args: &Args) -> Result<()> {
    let cameras = crate::synth::load_cameras(args.cameras.as_deref())?;
    let work = args.work.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("la3d-score-study-{}", std::process::id()))
    });
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed ^ 0x5c0e_5c0e);
    let mut dump = match &args.dump {
        Some(path) => Some(std::io::BufWriter::new(
            std::fs::File::create(path).with_context(|| format!("{}", path.display()))?,
        )),
        None => None,
    };
    let mut worlds: Vec<(String, Profile, Option<ErrorModel>)> =
        [Profile::Clean, Profile::Realistic, Profile::Hard]
            .into_iter()
            .map(|p| (p.name().to_string(), p, None))
            .collect();
    for k in 0..args.outside {
        worlds.push((
            format!("outside {}", k + 1),
            Profile::Hard,
            Some(drawn_outside(&mut rng)),
        ));
    }
    println!(
        "la3d score-study: {} images per world, seed {} (worlds outside the profiles drawn from seed {} ^ 0x5c0e5c0e); bad = IoU < {BAD_IOU}",
        args.images, args.seed, args.seed
    );
    println!(
        "{:<10} {:>5} {:<34}   {:<34}",
        "", "", "true IoU:", "relative:"
    );
    println!(
        "{:<10} {:>5} {:>5} {:>11} {:>20}   {:>5} {:>11} {:>20}  errors",
        "world",
        "boxes",
        "bad",
        "rho own/set",
        "1st fifth own/set",
        "bad",
        "rho own/set",
        "1st fifth own/set"
    );
    for (name, profile, errors) in &worlds {
        let dir = work.join(name.replace(' ', "-"));
        let options = SynthOptions {
            images: args.images,
            seed: args.seed,
            profile: *profile,
            cameras: cameras.clone(),
            errors: *errors,
        };
        let (coco, gt) = crate::quality::world(&options, &dir)?;
        let (labels, _) = label_dataset(
            &coco,
            &la3d_pipeline::jobs::Sources::artifacts(&dir.join("artifacts")),
            &SelectionRules::default(),
            &PipelineConfig::default(),
        );
        // The dataset score (`la3d_pipeline::dataset_score`), which orders the review, and
        // the box's own.
        let scores: Vec<f64> = labels
            .annotations
            .iter()
            .map(|a| la3d_pipeline::dataset_score::of(a).unwrap_or(0.0))
            .collect();
        let own: Vec<f64> = labels
            .annotations
            .iter()
            .map(|a| a.score.unwrap_or(0.0))
            .collect();
        let mut cells = Vec::new();
        let mut per_box_ious = Vec::new();
        // The true IoU as is, and after each image's best common scale (the relative
        // layout, what a box's own evidence can know: a global metric-depth scale leaves no
        // trace in one box).
        for relative in [false, true] {
            let options = Options {
                relative,
                relative_scale_step: 0.01,
                ..Options::default()
            };
            let (_, per_object) = evaluate_3d(&gt, &Predictions::Coco3d(labels.clone()), &options);
            let iou_of: std::collections::HashMap<u64, f64> = per_object
                .iter()
                .filter_map(|o| Some((o.best_prediction_id?, o.iou3d)))
                .collect();
            let ious: Vec<f64> = labels
                .annotations
                .iter()
                .map(|a| iou_of.get(&a.id).copied().unwrap_or(0.0))
                .collect();
            let bad = ious.iter().filter(|i| **i < BAD_IOU).count();
            per_box_ious.push(ious.clone());
            cells.push(format!(
                "{:>5} {:>5.2} {:>5.2} {:>3.0} / {:>3.0} % ({:>3.0} %)",
                bad,
                spearman(&own, &ious),
                spearman(&scores, &ious),
                100.0 * first_fifth_share(&own, &ious),
                100.0 * first_fifth_share(&scores, &ious),
                100.0 * first_fifth_ceiling(&ious)
            ));
        }
        if let Some(out) = dump.as_mut() {
            for (k, a) in labels.annotations.iter().enumerate() {
                let row = serde_json::json!({
                    "world": name,
                    "image_id": a.image_id,
                    "coco_annotation_id": a.coco_annotation_id,
                    "category": a.category_name,
                    "center": a.center_cam,
                    "dimensions": a.dimensions,
                    "visibility": a.visibility,
                    "truncation": a.truncation,
                    "score": scores[k],
                    "own_score": own[k],
                    "diagnostics": a.diagnostics,
                    "iou": per_box_ious[0][k],
                    "relative_iou": per_box_ious[1][k],
                });
                writeln!(out, "{row}")?;
            }
        }
        let e = errors.unwrap_or_else(|| ErrorModel::of(*profile));
        println!(
            "{:<10} {:>5} {}   {}  warp {:.3}, noise {:.3}/{:.3}, focal {:.2}, outliers {:.2}, scale {:.2}, stretch {:.2}",
            name,
            scores.len(),
            cells[0],
            cells[1],
            e.relative_warp,
            e.relative_noise,
            e.metric_noise,
            e.focal_error,
            e.outlier_fraction,
            e.metric_scale_error,
            e.axis_stretch
        );
    }
    if let Some(mut out) = dump {
        out.flush()?;
    }
    println!(
        "rho: Spearman of the box's own score and of the dataset score (the one the review \
         orders by) with the IoU; 1st fifth: the share of the bad boxes each one's lowest \
         fifth holds; (max): the most a fifth of the boxes can hold; goals: Spearman >= 0.6 \
         and first fifth >= 50 % on every world"
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spearman_and_the_first_fifth_have_known_answers() {
        // Monotone: 1; reversed: -1; ties share their mean rank (scipy's spearmanr of
        // [1, 2, 2, 3] and [1, 2, 3, 4] is 0.9486832980505138).
        assert!((spearman(&[1.0, 2.0, 3.0], &[10.0, 20.0, 30.0]) - 1.0).abs() < 1e-12);
        assert!((spearman(&[1.0, 2.0, 3.0], &[3.0, 2.0, 1.0]) + 1.0).abs() < 1e-12);
        assert!(
            (spearman(&[1.0, 2.0, 2.0, 3.0], &[1.0, 2.0, 3.0, 4.0]) - 0.948_683_298_050_513_8)
                .abs()
                < 1e-12
        );
        // Ten boxes, two bad: the lowest-scored two are one bad and one good.
        let scores = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0];
        let ious = [0.1, 0.6, 0.7, 0.8, 0.1, 0.6, 0.7, 0.8, 0.9, 0.9];
        assert!((first_fifth_share(&scores, &ious) - 0.5).abs() < 1e-12);
        assert_eq!(first_fifth_ceiling(&ious), 1.0);
        assert!((first_fifth_ceiling(&[0.0; 10]) - 0.2).abs() < 1e-12);
    }
}
