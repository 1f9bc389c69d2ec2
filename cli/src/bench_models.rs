//! `la3d bench-models`: each configured model's latency per call and throughput on real
//! images, then the scene stage (and, given a COCO file, the object stage) end to end, so a
//! machine with a GPU, or a model server, is measured with one command: `--concurrency`
//! calls in flight at once, failures counted per row (the first one's message printed)
//! rather than ending the run, and objects per hour at the end.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use la3d_formats::coco::{parse_instances, Dataset, Image};
use la3d_models::{Models, ModelsConfig, RgbImage};
use la3d_pipeline::jobs::{
    coco3d_image, run_object, run_scene, ObjectOutcome, ObjectTask, Sources,
};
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
    /// Calls in flight at once, as that many workers on this host would send them (a model
    /// server batches concurrent requests).
    #[arg(long, default_value_t = 1)]
    concurrency: usize,
}

/// One row of the table: each call's milliseconds, the calls that failed (the first
/// failure's message kept), and the wall time of the run of all its calls.
struct Row {
    name: String,
    ms: Vec<f64>,
    errors: usize,
    first_error: Option<String>,
    wall_s: f64,
}

/// The rows of the table, measured `concurrency` calls at a time.
struct Timings {
    concurrency: usize,
    rows: Vec<Row>,
}

impl Timings {
    /// `call` on every item, `concurrency` at once (threads pulling the next item, as that
    /// many workers would); each result kept in the item's place, a failure counted and
    /// left out (`None`) rather than ending the run.
    fn measure<T: Sync, R: Send>(
        &mut self,
        name: &str,
        items: &[T],
        call: impl Fn(&T) -> Result<R> + Sync,
    ) -> Vec<Option<R>> {
        let next = std::sync::atomic::AtomicUsize::new(0);
        let started = Instant::now();
        let mut done: Vec<(usize, f64, Result<R>)> = std::thread::scope(|scope| {
            let workers: Vec<_> = (0..self.concurrency.clamp(1, items.len().max(1)))
                .map(|_| {
                    scope.spawn(|| {
                        let mut mine = Vec::new();
                        loop {
                            let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                            let Some(item) = items.get(i) else { break };
                            let at = Instant::now();
                            let out = call(item);
                            mine.push((i, at.elapsed().as_secs_f64() * 1e3, out));
                        }
                        mine
                    })
                })
                .collect();
            workers
                .into_iter()
                .flat_map(|w| w.join().unwrap_or_default())
                .collect()
        });
        let wall_s = started.elapsed().as_secs_f64();
        done.sort_by_key(|(i, _, _)| *i);
        let mut row = Row {
            name: name.to_string(),
            ms: Vec::new(),
            errors: 0,
            first_error: None,
            wall_s,
        };
        let mut results = Vec::with_capacity(done.len());
        for (_, ms, out) in done {
            match out {
                Ok(r) => {
                    row.ms.push(ms);
                    results.push(Some(r));
                }
                Err(e) => {
                    row.errors += 1;
                    row.first_error.get_or_insert_with(|| format!("{e:#}"));
                    results.push(None);
                }
            }
        }
        self.rows.push(row);
        results
    }

    fn row(&self, name: &str) -> Option<&Row> {
        self.rows.iter().find(|r| r.name == name)
    }

    fn print(&self) {
        println!(
            "{:<34} {:>6} {:>6} {:>10} {:>10} {:>10}",
            "model or stage", "calls", "errors", "p50 ms", "p90 ms", "per s"
        );
        for row in &self.rows {
            let mut sorted = row.ms.clone();
            sorted.sort_by(f64::total_cmp);
            let at = |q: f64| {
                let last = sorted.len().saturating_sub(1) as f64;
                sorted
                    .get((last * q).round() as usize)
                    .copied()
                    .unwrap_or(f64::NAN)
            };
            println!(
                "{:<34} {:>6} {:>6} {:>10.1} {:>10.1} {:>10.2}",
                row.name,
                sorted.len() + row.errors,
                row.errors,
                at(0.5),
                at(0.9),
                sorted.len() as f64 / row.wall_s.max(1e-9)
            );
        }
        for row in &self.rows {
            if let Some(e) = &row.first_error {
                println!("{}: {} failed; the first: {e}", row.name, row.errors);
            }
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
    let mut t = Timings {
        concurrency: args.concurrency.max(1),
        rows: Vec::new(),
    };
    // Every image `repeat` times, in turn: the calls of each model's row.
    let calls: Vec<&RgbImage> = (0..args.repeat.max(1))
        .flat_map(|_| images.iter().map(|(_, pixels)| pixels))
        .collect();
    if let Some(m) = &models.relative_geometry {
        t.measure("relative_geometry", &calls, |pixels| {
            Ok(m.relative_geometry(pixels)?)
        });
    }
    if let Some(m) = &models.metric_depth {
        t.measure("metric_depth", &calls, |pixels| {
            let focal = Some(f64::from(pixels.width().max(pixels.height())));
            Ok(m.metric_depth(pixels, focal)?)
        });
    }
    if let Some(m) = &models.segmentation {
        t.measure("segmentation (1 box)", &calls, |pixels| {
            let (w, h) = (f64::from(pixels.width()), f64::from(pixels.height()));
            Ok(m.segment_boxes(pixels, &[[w / 4.0, h / 4.0, w * 0.75, h * 0.75]])?)
        });
    }
    // Super-resolution sees object crops: the centre 128 x 128 (or less).
    let crops: Vec<RgbImage> = calls
        .iter()
        .map(|pixels| {
            let (w, h) = pixels.dimensions();
            let side = w.min(h).min(128);
            image::imageops::crop_imm(*pixels, (w - side) / 2, (h - side) / 2, side, side)
                .to_image()
        })
        .collect();
    let sr = &models.super_resolution;
    t.measure("super_resolution (128 px crop)", &crops, |crop| {
        Ok(sr.upscale(crop)?)
    });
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
        let listed: Vec<&Image> = images.iter().map(|(image, _)| image).collect();
        scenes = t.measure("scene stage", &listed, |image| {
            run_scene(&sources, image, &pipeline)
                .map(|(scene, _)| scene)
                .map_err(|e| anyhow::anyhow!("{e}"))
        });
    }
    if let (Some(coco), false) = (&coco, scenes.is_empty()) {
        let names: std::collections::HashMap<u64, &str> = coco
            .categories
            .iter()
            .map(|c| (c.id, c.name.as_str()))
            .collect();
        let rules = la3d_formats::selection::SelectionRules::default();
        let mut objects = Vec::new();
        for (position, ((image, _), scene)) in images.iter().zip(&scenes).enumerate() {
            // An image whose scene failed is counted in the scene row; its objects are not run.
            let Some(scene) = scene else { continue };
            let c3 = coco3d_image(position, image, &scene.camera);
            for annotation in coco.annotations.iter().filter(|a| a.image_id == image.id) {
                objects.push((image, c3.clone(), annotation, scene));
            }
        }
        t.measure(
            "object stage",
            &objects,
            |(image, c3, annotation, scene)| {
                let task = ObjectTask {
                    image,
                    coco3d_image: c3,
                    annotation,
                    category_name: names.get(&annotation.category_id).copied().unwrap_or(""),
                    visibility: None,
                };
                match run_object(&sources, scene, &task, &rules, &pipeline) {
                    Err(e) => Err(anyhow::anyhow!("{e}")),
                    // An object whose models failed is a failure of the stage; one the selection
                    // rules skip is not.
                    Ok(ObjectOutcome::Unlabelled {
                        stage,
                        code,
                        detail,
                        ..
                    }) if stage == "pipeline" => Err(anyhow::anyhow!("{code}: {detail}")),
                    Ok(_) => Ok(()),
                }
            },
        );
    }
    std::fs::remove_dir_all(&cache).ok();
    t.print();
    if let (Some(scenes), Some(objects)) = (t.row("scene stage"), t.row("object stage")) {
        let boxed = objects.ms.len();
        if boxed > 0 {
            let seconds = scenes.wall_s + objects.wall_s;
            println!(
                "end to end: {boxed} objects in {seconds:.1} s at {} at once: {:.0} objects per hour on \
                 this host (the paper: about one minute an object on an A40, 60 an hour)",
                t.concurrency,
                boxed as f64 * 3600.0 / seconds
            );
        }
    }
    Ok(())
}
