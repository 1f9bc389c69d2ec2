//! `la3d render`: pictures of 3D labels (box overlays, top-down views, PLY scenes).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use la3d_formats::coco3d::{corners_of, parse_coco3d, Annotation, Coco3dFile};
use la3d_formats::npy::read_npy;
use la3d_geometry::iou::iou_omni3d;
use la3d_geometry::PinholeCamera;
use la3d_render::canvas::Canvas;
use la3d_render::overlay::{box_score, canvas_from_image, draw_box, png_from_canvas};
use la3d_render::{draw_boxes, scene_ply, top_down, DrawBox, TopDown};

#[derive(clap::Args)]
pub struct Args {
    /// The labels: an Omni3D / COCO3D JSON file.
    #[arg(long)]
    coco3d: PathBuf,
    /// Where the images are (`file_path` is resolved against it, then its file name).
    #[arg(long)]
    images: PathBuf,
    /// The artifacts folder (`<stem>/depth_map.npy` or `metric_depth.npy`) for PLY scenes.
    #[arg(long)]
    artifacts: Option<PathBuf>,
    /// Ground truth to draw in the top-down view and to rank by true 3D IoU.
    #[arg(long)]
    gt: Option<PathBuf>,
    #[arg(long)]
    out: PathBuf,
    /// `worst:N`: only the N images whose worst box scores lowest (per-box score, or with
    /// --gt the true 3D IoU), worst first.
    #[arg(long)]
    only: Option<String>,
}

fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("reading {}", path.display()))
}

/// Lower is worse: the image's worst box.
fn image_scores(labels: &Coco3dFile, gt: Option<&Coco3dFile>) -> HashMap<u64, f64> {
    let mut gt_cells: HashMap<(u64, u64), Vec<&Annotation>> = HashMap::new();
    for b in gt.iter().flat_map(|g| &g.annotations) {
        gt_cells
            .entry((b.image_id, b.category_id))
            .or_default()
            .push(b);
    }
    let mut labelled: std::collections::HashSet<(u64, u64)> = std::collections::HashSet::new();
    let mut scores: HashMap<u64, f64> = HashMap::new();
    for a in &labels.annotations {
        labelled.insert((a.image_id, a.category_id));
        let s = if gt.is_some() {
            gt_cells
                .get(&(a.image_id, a.category_id))
                .into_iter()
                .flatten()
                .map(|b| iou_omni3d(&corners_of(&a.bbox3D_cam), &corners_of(&b.bbox3D_cam)))
                .fold(0.0, f64::max)
        } else {
            box_score(a).unwrap_or(1.0)
        };
        let e = scores.entry(a.image_id).or_insert(f64::INFINITY);
        *e = e.min(s);
    }
    // A ground-truth box nobody labelled is as bad as it gets.
    for key in gt_cells.keys() {
        if !labelled.contains(key) {
            scores.insert(key.0, 0.0);
        }
    }
    scores
}

pub fn run(args: &Args) -> Result<()> {
    let labels = parse_coco3d(
        &args.coco3d.display().to_string(),
        &read_file(&args.coco3d)?,
    )?;
    let gt = match &args.gt {
        Some(p) => Some(parse_coco3d(&p.display().to_string(), &read_file(p)?)?),
        None => None,
    };
    let mut order: Vec<&la3d_formats::coco3d::Image> = labels.images.iter().collect();
    if let Some(only) = &args.only {
        let n: usize = only
            .strip_prefix("worst:")
            .and_then(|v| v.parse().ok())
            .with_context(|| format!("--only {only}: expected worst:N"))?;
        let scores = image_scores(&labels, gt.as_ref());
        order.sort_by(|a, b| {
            let (sa, sb) = (
                scores.get(&a.id).copied().unwrap_or(f64::INFINITY),
                scores.get(&b.id).copied().unwrap_or(f64::INFINITY),
            );
            sa.total_cmp(&sb).then(a.id.cmp(&b.id))
        });
        order.truncate(n);
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut failures = 0;
    for image in order {
        let rel = Path::new(&image.file_path);
        let mut path = args.images.join(rel);
        if !path.is_file() {
            path = args.images.join(rel.file_name().unwrap_or_default());
        }
        let stem = rel
            .file_stem()
            .map_or_else(|| image.id.to_string(), |s| s.to_string_lossy().to_string());
        let decoded = std::fs::read(&path)
            .map_err(|e| e.to_string())
            .and_then(|bytes| canvas_from_image(&bytes).map_err(|e| e.to_string()));
        let mut canvas = match decoded {
            Ok(c) => c,
            Err(e) => {
                eprintln!(
                    "image {} ({}): cannot read {}: {e}",
                    image.id,
                    image.file_path,
                    path.display()
                );
                failures += 1;
                continue;
            }
        };
        let camera = PinholeCamera::from_k(image.k, canvas.width, canvas.height)
            .with_context(|| format!("image {}: field `K`", image.id))?;
        let photo = canvas.clone();
        let boxes: Vec<DrawBox> = labels
            .annotations
            .iter()
            .filter(|a| a.image_id == image.id)
            .map(draw_box)
            .collect();
        let gt_boxes: Vec<DrawBox> = gt
            .iter()
            .flat_map(|g| g.annotations.iter().filter(|a| a.image_id == image.id))
            .map(draw_box)
            .collect();
        draw_boxes(&mut canvas, &camera, &boxes);
        save_png(&canvas, &args.out.join(format!("{stem}_boxes.png")))?;
        let top = top_down(&camera, &boxes, &gt_boxes, &TopDown::default());
        save_png(&top, &args.out.join(format!("{stem}_topdown.png")))?;
        if let Some(dir) = &args.artifacts {
            let candidates = [
                dir.join(&stem).join("depth_map.npy"),
                dir.join(&stem).join("metric_depth.npy"),
            ];
            if let Some(depth_path) = candidates.iter().find(|p| p.is_file()) {
                let depth = read_npy(&read_file(depth_path)?)
                    .with_context(|| format!("{}", depth_path.display()))?;
                if depth.shape != [camera.height as usize, camera.width as usize] {
                    bail!(
                        "{}: shape {:?} differs from the image's {}x{}",
                        depth_path.display(),
                        depth.shape,
                        camera.height,
                        camera.width
                    );
                }
                let z: Vec<f32> = depth.data.iter().map(|v| *v as f32).collect();
                let ply = scene_ply(&camera, &z, Some(&photo), &boxes);
                let out = args.out.join(format!("{stem}_scene.ply"));
                std::fs::write(&out, ply).with_context(|| format!("writing {}", out.display()))?;
            }
        }
    }
    println!("pictures written to {}", args.out.display());
    if failures > 0 {
        bail!("{failures} images could not be read");
    }
    Ok(())
}

fn save_png(c: &Canvas, path: &Path) -> Result<()> {
    let png = png_from_canvas(c).with_context(|| format!("{}", path.display()))?;
    std::fs::write(path, png).with_context(|| format!("writing {}", path.display()))
}
