//! `la3d bench-models`: each configured model's latency per call and throughput on real
//! images, then the scene stage (and, given a COCO file, the object stage) end to end, so a
//! machine with a GPU, or a model server, is measured with one command.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use la3d_formats::coco::{parse_instances, Dataset, Image};
use la3d_models::{Models, ModelsConfig, RgbImage};
use la3d_pipeline::jobs::{coco3d_image, run_object, run_scene, ObjectTask, Sources};
use la3d_pipeline::PipelineConfig;

#[derive(clap::Args)]
pub struct Args {
    /// The models file to measure.
    #[arg(long)]
    models: PathBuf,
    /// A folder of images (PNG or JPEG), or the images of `--coco`.
    #[arg(long)]
    images: PathBuf,
    /// Calls per image and model.
    #[arg(long, default_value_t = 3)]
    repeat: usize,
    /// A COCO file of those images: also time the object stage on its annotations.
    #[arg(long)]
    coco: Option<PathBuf>,
    /// Precomputed outputs for what the models file leaves to the artifacts folder.
    #[arg(long)]
    artifacts: Option<PathBuf>,
}

/// Milliseconds of each call, and the rows of the table.
struct Timings {
    rows: Vec<(String, Vec<f64>)>,
}

impl Timings {
    fn time<T>(&mut self, name: &str, f: impl FnOnce() -> Result<T>) -> Result<T> {
        let started = Instant::now();
        let out = f().with_context(|| name.to_string())?;
        let ms = started.elapsed().as_secs_f64() * 1e3;
        match self.rows.iter_mut().find(|(n, _)| n == name) {
            Some((_, v)) => v.push(ms),
            None => self.rows.push((name.to_string(), vec![ms])),
        }
        Ok(out)
    }

    fn print(&self) {
        println!(
            "{:<34} {:>6} {:>10} {:>10} {:>10}",
            "model or stage", "calls", "p50 ms", "p90 ms", "per s"
        );
        for (name, ms) in &self.rows {
            let mut sorted = ms.clone();
            sorted.sort_by(f64::total_cmp);
            let at = |q: f64| sorted[((sorted.len() - 1) as f64 * q).round() as usize];
            let total: f64 = sorted.iter().sum();
            println!(
                "{:<34} {:>6} {:>10.1} {:>10.1} {:>10.2}",
                name,
                sorted.len(),
                at(0.5),
                at(0.9),
                sorted.len() as f64 / (total / 1e3).max(1e-9)
            );
        }
    }
}

/// The images with their pixels: those of `coco`, else every PNG or JPEG in the folder.
fn images_in(args: &Args, coco: Option<&Dataset>) -> Result<Vec<(Image, RgbImage)>> {
    let listed: Vec<Image> = match coco {
        Some(coco) => coco.images.clone(),
        None => {
            let mut names: Vec<String> = std::fs::read_dir(&args.images)
                .with_context(|| args.images.display().to_string())?
                .filter_map(|e| e.ok())
                .filter(|e| e.path().is_file())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| {
                    let n = n.to_ascii_lowercase();
                    n.ends_with(".png") || n.ends_with(".jpg") || n.ends_with(".jpeg")
                })
                .collect();
            names.sort();
            names
                .into_iter()
                .zip(1u64..)
                .map(|(file_name, id)| Image {
                    id,
                    file_name,
                    width: 0,
                    height: 0,
                    k: None,
                })
                .collect()
        }
    };
    let mut out = Vec::new();
    for mut image in listed {
        let path = la3d_pipeline::artifacts::file_under(&args.images, &image.file_name)
            .map_err(anyhow::Error::msg)?;
        let pixels = image::open(&path)
            .with_context(|| path.display().to_string())?
            .to_rgb8();
        (image.width, image.height) = pixels.dimensions();
        out.push((image, pixels));
    }
    if out.is_empty() {
        bail!("{}: no PNG or JPEG images", args.images.display());
    }
    Ok(out)
}

pub fn run(args: &Args) -> Result<()> {
    let config = ModelsConfig::load(&args.models)?;
    let started = Instant::now();
    let models = Models::load(&config).with_context(|| format!("{}", args.models.display()))?;
    println!(
        "la3d bench-models: {} loaded in {:.0} ms; {} calls per image",
        args.models.display(),
        started.elapsed().as_secs_f64() * 1e3,
        args.repeat
    );
    let coco = match &args.coco {
        Some(file) => {
            let bytes = std::fs::read(file).with_context(|| file.display().to_string())?;
            Some(parse_instances(&file.display().to_string(), &bytes)?)
        }
        None => None,
    };
    let images = images_in(args, coco.as_ref())?;
    let mut t = Timings { rows: Vec::new() };
    for (_, pixels) in &images {
        let (w, h) = pixels.dimensions();
        for _ in 0..args.repeat.max(1) {
            if let Some(m) = &models.relative_geometry {
                t.time("relative_geometry", || Ok(m.relative_geometry(pixels)?))?;
            }
            if let Some(m) = &models.metric_depth {
                let focal = Some(f64::from(w.max(h)));
                t.time("metric_depth", || Ok(m.metric_depth(pixels, focal)?))?;
            }
            if let Some(m) = &models.segmentation {
                let half = [
                    f64::from(w) / 4.0,
                    f64::from(h) / 4.0,
                    f64::from(w) * 0.75,
                    f64::from(h) * 0.75,
                ];
                t.time("segmentation (1 box)", || {
                    Ok(m.segment_boxes(pixels, &[half])?)
                })?;
            }
            // Super-resolution sees object crops: the centre 128 x 128 (or less).
            let side = w.min(h).min(128);
            let crop =
                image::imageops::crop_imm(pixels, (w - side) / 2, (h - side) / 2, side, side)
                    .to_image();
            let sr = &models.super_resolution;
            t.time("super_resolution (128 px crop)", || Ok(sr.upscale(&crop)?))?;
        }
    }
    let cache = std::env::temp_dir().join(format!("la3d-bench-models-{}", std::process::id()));
    std::fs::create_dir_all(&cache)?;
    let sources = Sources {
        artifacts: args.artifacts.clone(),
        images: Some(args.images.clone()),
        scene_cache: Some(cache.clone()),
        models: models.clone(),
    };
    let pipeline = PipelineConfig::default();
    let scene_runs = config.scene_from_artifacts() && args.artifacts.is_none();
    let mut scenes = Vec::new();
    if scene_runs {
        println!("(no depth model and no --artifacts: the scene stage is not timed)");
    } else {
        for (image, _) in &images {
            let (scene, _) = t.time("scene stage", || {
                run_scene(&sources, image, &pipeline).map_err(|e| anyhow::anyhow!("{e}"))
            })?;
            scenes.push(scene);
        }
    }
    if let (Some(coco), false) = (&coco, scenes.is_empty()) {
        let names: std::collections::HashMap<u64, &str> = coco
            .categories
            .iter()
            .map(|c| (c.id, c.name.as_str()))
            .collect();
        let rules = la3d_formats::selection::SelectionRules::default();
        for (position, ((image, _), scene)) in images.iter().zip(&scenes).enumerate() {
            let c3 = coco3d_image(position, image, &scene.camera);
            for annotation in coco.annotations.iter().filter(|a| a.image_id == image.id) {
                let task = ObjectTask {
                    image,
                    coco3d_image: &c3,
                    annotation,
                    category_name: names.get(&annotation.category_id).copied().unwrap_or(""),
                    visibility: None,
                };
                t.time("object stage", || {
                    run_object(&sources, scene, &task, &rules, &pipeline)
                        .map_err(|e| anyhow::anyhow!("{e}"))
                })?;
            }
        }
    }
    std::fs::remove_dir_all(&cache).ok();
    t.print();
    Ok(())
}
