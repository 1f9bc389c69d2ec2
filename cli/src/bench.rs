//! `la3d bench`: the geometry benchmarks as a table, with the targets they must meet.
//!
//! The same loads as the criterion benchmarks (`cargo bench -p la3d-geometry`), timed with a
//! plain clock on one thread, plus accuracy rates of the PnP acceptance regimes.

use std::hint::black_box;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use la3d_geometry::iou::{box3d_overlap, overlap_unchecked};
use la3d_geometry::pnp::{solve_pnp_ransac, PnpRansacConfig};
use la3d_geometry::ransac::{fit_scale_ransac, ScaleFitMethod, ScaleRansacConfig};
use la3d_geometry::raster::{render_into, Render, RenderOptions};
use la3d_geometry::scenarios::{
    overlapping_corner_pairs, pnp_trial, pose_errors, raster_workload, scale_fit_data, PnpRegime,
    ScaleOutliers,
};
use la3d_geometry::Vector3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

#[derive(clap::Args)]
pub struct Args {
    /// Short runs (about 10 s in all) instead of the full measurement.
    #[arg(long)]
    quick: bool,
    /// Seed of every generated load.
    #[arg(long, default_value_t = 20261213)]
    seed: u64,
    /// Also write the results as JSON.
    #[arg(long)]
    json: Option<std::path::PathBuf>,
    /// Exit with an error when a target is missed.
    #[arg(long)]
    check: bool,
    /// Write the evaluation benchmark's ground truth and predictions (gt.json, pred.json)
    /// into this folder, for timing other evaluators on the same data.
    #[arg(long)]
    write_eval_data: Option<std::path::PathBuf>,
}

#[derive(Serialize)]
struct Row {
    name: String,
    unit: &'static str,
    value: f64,
    /// `(">=", x)` or `("<=", x)`.
    target: Option<(&'static str, f64)>,
}

impl Row {
    fn met(&self) -> Option<bool> {
        self.target.map(|(op, t)| {
            if op == ">=" {
                self.value >= t
            } else {
                self.value <= t
            }
        })
    }
}

/// Runs `f` repeatedly for at least `budget`, returning seconds per call (best of the
/// batches, to keep scheduler noise out).
fn time_per_call(budget: Duration, mut f: impl FnMut()) -> f64 {
    f();
    let start = Instant::now();
    let mut best = f64::INFINITY;
    while start.elapsed() < budget {
        let t = Instant::now();
        let mut calls = 0u32;
        while t.elapsed() < budget / 10 || calls == 0 {
            f();
            calls += 1;
        }
        best = best.min(t.elapsed().as_secs_f64() / f64::from(calls));
    }
    best
}

pub fn run(args: &Args) -> Result<()> {
    let budget = if args.quick {
        Duration::from_millis(700)
    } else {
        Duration::from_secs(3)
    };
    let pnp_trials = if args.quick { 200 } else { 1000 };
    println!(
        "la3d bench: seed {}, {} mode, one thread",
        args.seed,
        if args.quick { "quick" } else { "full" }
    );
    let mut rows = Vec::new();

    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let pairs = overlapping_corner_pairs(&mut rng, 1000);
    let per = time_per_call(budget, || {
        for (a, b) in &pairs {
            black_box(box3d_overlap(black_box(a), black_box(b)).ok());
        }
    });
    rows.push(Row {
        name: "IoU, overlapping pairs (strict, checked)".into(),
        unit: "pairs/s",
        value: pairs.len() as f64 / per,
        target: Some((">=", 250_000.0)),
    });
    let far: Vec<_> = pairs
        .iter()
        .map(|(a, b)| (*a, b.map(|p| p + Vector3::new(100.0, 0.0, 0.0))))
        .collect();
    let per = time_per_call(budget, || {
        for (a, b) in &far {
            black_box(overlap_unchecked(black_box(a), black_box(b)));
        }
    });
    rows.push(Row {
        name: "IoU, disjoint pairs (bounding-sphere exit)".into(),
        unit: "pairs/s",
        value: far.len() as f64 / per,
        target: None,
    });

    for regime in [PnpRegime::OpenCv, PnpRegime::SmallFar] {
        let (max_deg, max_rel, rate) = regime.acceptance();
        let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
        let mut ok = 0;
        let mut seconds = 0.0;
        for i in 0..pnp_trials {
            let t = pnp_trial(regime, &mut rng);
            let config = PnpRansacConfig {
                seed: args.seed ^ i as u64,
                ..Default::default()
            };
            let start = Instant::now();
            let solution = solve_pnp_ransac(&t.points_in_obj, &t.pixels, &t.camera, &config);
            seconds += start.elapsed().as_secs_f64();
            if let Ok(s) = solution {
                let (deg, rel) = pose_errors(&s.cam_from_obj, &t.cam_from_obj);
                ok += usize::from(deg < max_deg && rel < max_rel);
            }
        }
        rows.push(Row {
            name: format!(
                "PnP {} regime: success ({pnp_trials} trials)",
                regime.name()
            ),
            unit: "%",
            value: 100.0 * ok as f64 / pnp_trials as f64,
            target: Some((">=", 100.0 * rate)),
        });
        rows.push(Row {
            name: format!("PnP {} regime: time per solve", regime.name()),
            unit: "ms",
            value: 1e3 * seconds / pnp_trials as f64,
            target: None,
        });
    }

    let (mesh, camera, pose) = raster_workload();
    let mut out = Render::empty();
    for (shade, label, target) in [
        (false, "depth + mask", Some(("<=", 5.0))),
        (true, "depth + mask + RGB", None),
    ] {
        let options = RenderOptions {
            shade,
            ..Default::default()
        };
        let per = time_per_call(budget, || {
            render_into(&mut out, &mesh, &camera, &pose, &options)
        });
        rows.push(Row {
            name: format!(
                "Rasterise {} triangles at 512x512, {label}",
                mesh.triangles.len()
            ),
            unit: "ms",
            value: per * 1e3,
            target,
        });
    }

    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let (x, y) = scale_fit_data(&mut rng, 100_000, 2.0, ScaleOutliers::Multiplicative);
    for (label, method) in [
        ("reference (scikit-learn)", ScaleFitMethod::Reference),
        (
            "one-point",
            ScaleFitMethod::OnePoint {
                relative_threshold: 0.1,
            },
        ),
    ] {
        let config = ScaleRansacConfig {
            method,
            ..Default::default()
        };
        let per = time_per_call(budget, || {
            black_box(fit_scale_ransac(&x, &y, &config).ok());
        });
        rows.push(Row {
            name: format!("Scale fit, 100,000 points, {label}"),
            unit: "ms",
            value: per * 1e3,
            target: None,
        });
    }

    // COCO train2017's shape (118k images, 860k annotations, 450 MB); a tenth in quick mode.
    let images = if args.quick { 11_800 } else { 118_000 };
    let bytes = la3d_formats::scenarios::synthetic_instances_json(images, 7, 24, args.seed);
    let size_mb = bytes.len() as f64 / 1e6;
    let before = memory_kb("VmRSS:");
    let reset = std::fs::write("/proc/self/clear_refs", "5").is_ok();
    let start = Instant::now();
    let dataset = la3d_formats::coco::parse_instances("synthetic instances.json", &bytes)
        .context("parsing the synthetic COCO file")?;
    let seconds = start.elapsed().as_secs_f64();
    let peak = memory_kb("VmHWM:");
    rows.push(Row {
        name: format!(
            "Parse COCO instances, {size_mb:.0} MB, {} annotations",
            dataset.annotations.len()
        ),
        unit: "MB/s",
        value: size_mb / seconds,
        target: None,
    });
    if let (true, Some(peak), Some(before)) = (reset, peak, before) {
        // The file's bytes are resident throughout, so the ratio counts them too.
        let base_without_file = before.saturating_sub(bytes.len() as u64 / 1024);
        rows.push(Row {
            name: "Parse COCO instances: peak memory / file size".into(),
            unit: "x",
            value: peak.saturating_sub(base_without_file) as f64 * 1024.0 / bytes.len() as f64,
            target: Some(("<=", 3.0)),
        });
    }
    drop(dataset);
    drop(bytes);

    let gt = la3d_eval::scenarios::ground_truth(1800, 3, 40, args.seed);
    let pred = la3d_eval::scenarios::predictions(&gt, 10, 0.1, args.seed + 1);
    if let Some(dir) = &args.write_eval_data {
        write_eval_data(dir, &gt, &pred)?;
    }
    let n_pred = match &pred {
        la3d_formats::coco3d::Predictions::List(l) => l.len(),
        la3d_formats::coco3d::Predictions::Coco3d(f) => f.annotations.len(),
    };
    for (relative, target) in [(false, 2.0), (true, 10.0)] {
        let options = la3d_eval::omni3d::Options {
            relative,
            ..Default::default()
        };
        let start = Instant::now();
        black_box(la3d_eval::omni3d::evaluate_3d(&gt, &pred, &options));
        rows.push(Row {
            name: format!(
                "Evaluate {} GT, {n_pred} predictions{}",
                gt.annotations.len(),
                if relative { ", relative layout" } else { "" }
            ),
            unit: "s",
            value: start.elapsed().as_secs_f64(),
            target: Some(("<=", target)),
        });
    }

    // The synthetic world: 200 realistic images (20 in quick mode), files discarded.
    let images = if args.quick { 20 } else { 200 };
    let options = crate::synth::bench_options(images, args.seed, la3d_synth::Profile::Realistic);
    let start = Instant::now();
    let mut bytes_out = 0usize;
    la3d_synth::generate(&options, &mut |_: &str, b: Vec<u8>| {
        bytes_out += b.len();
        Ok(())
    })?;
    let seconds = start.elapsed().as_secs_f64();
    rows.push(Row {
        name: format!(
            "Synthesize {images} realistic 640x480 images ({:.0} MB of files)",
            bytes_out as f64 / 1e6
        ),
        unit: "s/200 img",
        value: seconds * 200.0 / images as f64,
        target: Some(("<=", 60.0)),
    });

    // The pipeline's geometry per object (everything but model inference), on the
    // synthetic world's realistic artifacts.
    let dir = std::env::temp_dir().join(format!("la3d-bench-pipeline-{}", std::process::id()));
    let options = crate::synth::bench_options(
        if args.quick { 10 } else { 40 },
        args.seed,
        la3d_synth::Profile::Realistic,
    );
    la3d_synth::generate(&options, &mut crate::synth::write_into(&dir))?;
    let coco_path = dir.join("instances.json");
    let coco = la3d_formats::coco::parse_instances(
        &coco_path.display().to_string(),
        &std::fs::read(&coco_path)?,
    )?;
    let (labels, _) = la3d_pipeline::run::label_dataset(
        &coco,
        &la3d_pipeline::jobs::Sources::artifacts(&dir.join("artifacts")),
        &la3d_formats::selection::SelectionRules::default(),
        &la3d_pipeline::PipelineConfig::default(),
    );
    let _ = std::fs::remove_dir_all(&dir);
    let mut stages: Vec<[f64; 4]> = labels
        .annotations
        .iter()
        .filter_map(|a| a.diagnostics.as_ref()?.get("stage_ms").cloned())
        .filter_map(|t| {
            let get = |k: &str| t.get(k).and_then(|v| v.as_f64());
            let (p, s, b) = (get("pose")?, get("scale")?, get("box_fit")?);
            Some([p, s, b, p + s + b])
        })
        .collect();
    for (k, name) in [
        "PnP",
        "metric scale (renders, depth ratio)",
        "box fit",
        "all geometry",
    ]
    .iter()
    .enumerate()
    {
        stages.sort_by(|a, b| a[k].total_cmp(&b[k]));
        if let Some(median) = stages.get(stages.len() / 2) {
            rows.push(Row {
                name: format!("Object stage, {name}: median over {} objects", stages.len()),
                unit: "ms",
                value: median[k],
                target: (k == 3).then_some(("<=", 50.0)),
            });
        }
    }

    print_table(&rows);
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&rows)?;
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    let missed: Vec<&str> = rows
        .iter()
        .filter(|r| r.met() == Some(false))
        .map(|r| r.name.as_str())
        .collect();
    if args.check && !missed.is_empty() {
        bail!("targets missed: {}", missed.join("; "));
    }
    Ok(())
}

/// A `/proc/self/status` field in kB (Linux).
fn memory_kb(field: &str) -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(field))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

fn write_eval_data(
    dir: &std::path::Path,
    gt: &la3d_formats::coco3d::Coco3dFile,
    pred: &la3d_formats::coco3d::Predictions,
) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let gt_path = dir.join("gt.json");
    std::fs::write(&gt_path, serde_json::to_vec(gt)?)
        .with_context(|| format!("writing {}", gt_path.display()))?;
    let pred_path = dir.join("pred.json");
    let list = match pred {
        la3d_formats::coco3d::Predictions::List(l) => serde_json::to_vec(l)?,
        la3d_formats::coco3d::Predictions::Coco3d(f) => serde_json::to_vec(f)?,
    };
    std::fs::write(&pred_path, list).with_context(|| format!("writing {}", pred_path.display()))?;
    Ok(())
}

fn print_table(rows: &[Row]) {
    let width = rows.iter().map(|r| r.name.len()).max().unwrap_or(10);
    println!(
        "{:<width$}  {:>14}  {:<8}  {:<14}  status",
        "benchmark", "value", "unit", "target"
    );
    for r in rows {
        let target = r
            .target
            .map(|(op, t)| format!("{op} {}", fmt_value(t)))
            .unwrap_or_else(|| "-".into());
        let status = match r.met() {
            Some(true) => "met",
            Some(false) => "MISSED",
            None => "",
        };
        println!(
            "{:<width$}  {:>14}  {:<8}  {:<14}  {status}",
            r.name,
            fmt_value(r.value),
            r.unit,
            target
        );
    }
}

fn fmt_value(v: f64) -> String {
    if v >= 1000.0 {
        let s = format!("{:.0}", v);
        let mut out = String::new();
        for (i, c) in s.chars().enumerate() {
            if i > 0 && (s.len() - i) % 3 == 0 {
                out.push(',');
            }
            out.push(c);
        }
        out
    } else if v >= 10.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.3}")
    }
}
