//! A synthetic world with known 3D truth: COCO-style datasets of rendered scenes, their
//! ground-truth COCO3D boxes, and what the pipeline's models would return for them.
//!
//! Generation is pure and seeded: every file is handed to a sink as bytes, so the same
//! seed gives byte-identical output and the caller decides where files go.

pub mod catalogue;
pub mod models;
pub mod scene;

use la3d_formats::categories;
use la3d_formats::coco3d::{annotation_from_box, AnnotationSource, Image as Coco3dImage};
use la3d_formats::npy::{write_npy_f32, write_npy_f64};
use la3d_geometry::mesh::mesh_to_glb;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::json;
use thiserror::Error;

use scene::{render_scene, sample_scene, CameraModel};

#[derive(Debug, Error)]
pub enum SynthError {
    #[error("no camera models to draw from")]
    NoCameras,
    #[error("encoding {file}: {message}")]
    Encode { file: String, message: String },
    #[error("writing {file}: {source}")]
    Sink {
        file: String,
        #[source]
        source: std::io::Error,
    },
}

/// How wrong the simulated model outputs are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Profile {
    Clean,
    Realistic,
    Hard,
}

impl Profile {
    pub fn name(&self) -> &'static str {
        match self {
            Profile::Clean => "clean",
            Profile::Realistic => "realistic",
            Profile::Hard => "hard",
        }
    }
}

#[derive(Debug, Clone)]
pub struct SynthOptions {
    pub images: usize,
    pub seed: u64,
    pub profile: Profile,
    pub cameras: Vec<CameraModel>,
    /// The errors of the simulated models, when not the profile's own (worlds drawn
    /// outside the profiles, for checking what was tuned on them).
    pub errors: Option<models::ErrorModel>,
}

/// Camera models from COCO3D's `coco3d_val_oracle2d.json` (image sizes and K).
pub fn cameras_from_oracle_json(value: &serde_json::Value) -> Vec<CameraModel> {
    value
        .as_array()
        .map(|list| {
            list.iter()
                .filter_map(|e| {
                    Some(CameraModel {
                        width: u32::try_from(e.get("width")?.as_u64()?).ok()?,
                        height: u32::try_from(e.get("height")?.as_u64()?).ok()?,
                        focal_px: e.get("K")?.get(0)?.get(0)?.as_f64()?,
                    })
                })
                .filter(|c| c.width > 0 && c.height > 0 && c.focal_px > 0.0)
                .collect()
        })
        .unwrap_or_default()
}

/// COCO3D val's 2,010 cameras (image size and `K[0][0]`, in the file's order), embedded
/// so that the world needs nothing beside the repository; the table is derived from
/// `coco3d_val_oracle2d.json` by `scripts/fixtures/camera_table.py`, and a test checks
/// that it equals [`cameras_from_oracle_json`] of that file.
pub fn coco3d_val_cameras() -> Vec<CameraModel> {
    parse_camera_table(include_str!("../data/coco3d_val_cameras.csv"))
}

/// `width,height,focal_px` lines; `#` starts a comment line; malformed lines are skipped
/// (the embedded table has none, which its test checks by count).
fn parse_camera_table(text: &str) -> Vec<CameraModel> {
    text.lines()
        .filter(|line| !line.starts_with('#') && !line.trim().is_empty())
        .filter_map(|line| {
            let mut fields = line.split(',').map(str::trim);
            let camera = CameraModel {
                width: fields.next()?.parse().ok()?,
                height: fields.next()?.parse().ok()?,
                focal_px: fields.next()?.parse().ok()?,
            };
            (fields.next().is_none()
                && camera.width > 0
                && camera.height > 0
                && camera.focal_px > 0.0)
                .then_some(camera)
        })
        .collect()
}

/// Receives each generated file: its path relative to the output folder, and its bytes.
pub type FileSink<'a> = dyn FnMut(&str, Vec<u8>) -> std::io::Result<()> + 'a;

/// A seed for image `index` that does not depend on how many images are generated.
fn image_seed(seed: u64, index: usize) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (index as u64).wrapping_mul(0xD1B5_4A32_D192_ED03)
}

/// Image `index`'s scene and render, and the generator state that continues to draw its
/// model outputs (tests use it to compare files with the scene they came from).
/// `options.cameras` must not be empty.
pub fn image_scene(
    options: &SynthOptions,
    index: usize,
) -> (scene::Scene, scene::Rendered, ChaCha8Rng) {
    let mut rng = ChaCha8Rng::seed_from_u64(image_seed(options.seed, index));
    let model = options.cameras[rand::Rng::gen_range(&mut rng, 0..options.cameras.len().max(1))];
    let scene = sample_scene(&mut rng, &model);
    let rendered = render_scene(&scene);
    (scene, rendered, rng)
}

/// Generates the dataset, handing each file (relative path, bytes) to `sink`:
/// `images/<stem>.jpg`, `instances.json` (COCO, compressed-RLE visible masks),
/// `coco3d_gt.json` (ground truth) and `artifacts/<stem>/...` (the pipeline's artifacts
/// layout: `cam_params.json`, `depth_map.npy` (clean only), `relative_depth.npy`,
/// `metric_depth.npy`, `objects/<annotation id>.{glb,elevation.json,matches.npy}`), and
/// `synth_truth.json` (every error actually drawn, and each mesh's true pose).
pub fn generate(
    options: &SynthOptions,
    sink: &mut FileSink,
) -> Result<GenerationSummary, SynthError> {
    let errors = options
        .errors
        .unwrap_or_else(|| models::ErrorModel::of(options.profile));
    if options.cameras.is_empty() {
        return Err(SynthError::NoCameras);
    }
    let mut emit = |file: &str, bytes: Vec<u8>| {
        sink(file, bytes).map_err(|source| SynthError::Sink {
            file: file.to_string(),
            source,
        })
    };
    let mut coco_images = Vec::new();
    let mut coco_annotations = Vec::new();
    let mut c3_images = Vec::new();
    let mut c3_annotations = Vec::new();
    let mut used_categories = std::collections::BTreeSet::new();
    let mut truth_images = Vec::new();
    let mut summary = GenerationSummary::default();
    for index in 0..options.images {
        let (scene, rendered, mut rng) = image_scene(options, index);
        let stem = format!("{:06}", index + 1);
        let (w, h) = (scene.camera.width, scene.camera.height);

        let mut jpeg = Vec::new();
        let flat: Vec<u8> = rendered.rgb.iter().flatten().copied().collect();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 92)
            .encode(&flat, w, h, image::ExtendedColorType::Rgb8)
            .map_err(|e| SynthError::Encode {
                file: format!("images/{stem}.jpg"),
                message: e.to_string(),
            })?;
        emit(&format!("images/{stem}.jpg"), jpeg)?;

        let image_id = index as u64 + 1;
        coco_images.push(
            json!({"id": image_id, "file_name": format!("{stem}.jpg"), "width": w, "height": h}),
        );
        let c3_image = Coco3dImage {
            id: categories::COCO3D_IMAGE_ID_START_VAL + index as u64,
            dataset_id: i64::from(categories::COCO3D_DATASET_ID_VAL),
            width: w,
            height: h,
            file_path: format!("images/{stem}.jpg"),
            k: scene.camera.k_rows(),
            src_90_rotate: 0,
            src_flagged: false,
            coco_image_id: Some(image_id),
        };
        let depth = models::depth_outputs(&mut rng, &rendered.depth, &scene.camera, &errors);
        emit(
            &format!("artifacts/{stem}/cam_params.json"),
            serde_json::to_vec(&json!({"K": depth.camera.k_rows(), "W": w, "H": h}))
                .unwrap_or_default(),
        )?;
        let shape = [h as usize, w as usize];
        if options.profile == Profile::Clean {
            emit(
                &format!("artifacts/{stem}/depth_map.npy"),
                write_npy_f32(&shape, &rendered.depth.values_m),
            )?;
        }
        emit(
            &format!("artifacts/{stem}/relative_depth.npy"),
            write_npy_f32(&shape, &depth.relative),
        )?;
        emit(
            &format!("artifacts/{stem}/metric_depth.npy"),
            write_npy_f32(&shape, &depth.metric),
        )?;
        let mut object_truth = Vec::new();

        for (k, object) in scene.objects.iter().enumerate() {
            let mask = &rendered.visible_masks[k];
            let area = mask.area();
            if area == 0 {
                summary.hidden_objects += 1;
                continue;
            }
            let Some(category) = categories::by_name(object.blueprint.name) else {
                continue;
            };
            let rle = mask.to_run_length();
            let bbox = rle.bbox_xywh();
            let annotation_id = coco_annotations.len() as u64 + 1;
            used_categories.insert(category.coco_id);
            coco_annotations.push(json!({
                "id": annotation_id, "image_id": image_id, "category_id": category.coco_id,
                "bbox": bbox, "area": area, "iscrowd": 0,
                "segmentation": {"size": [h, w], "counts": rle.to_compressed_string()},
            }));
            let src = AnnotationSource {
                id: categories::COCO3D_ANNOTATION_ID_START_VAL + annotation_id,
                image: &c3_image,
                category,
                coco_bbox_xywh: Some(bbox),
                coco_annotation_id: Some(annotation_id),
                score: None,
                diagnostics: None,
            };
            let mut a =
                annotation_from_box(&src, &object.box_in_cam).map_err(|e| SynthError::Encode {
                    file: "coco3d_gt.json".into(),
                    message: e.to_string(),
                })?;
            a.visibility = a_visibility(area, rendered.amodal_areas[k]);
            a.truncation = truncation(&a.bbox2D_proj, &a.bbox2D_trunc);
            c3_annotations.push(a);
            let visible: Vec<usize> = mask
                .bits
                .iter()
                .enumerate()
                .filter(|(_, b)| **b)
                .map(|(i, _)| i)
                .collect();
            let out = models::object_outputs(
                &mut rng,
                object,
                &visible,
                &rendered.depth,
                &scene.camera,
                &errors,
                image_seed(options.seed, index) ^ annotation_id,
            );
            let dir = format!("artifacts/{stem}/objects/{annotation_id}");
            emit(&format!("{dir}.glb"), mesh_to_glb(&out.mesh))?;
            emit(
                &format!("{dir}.elevation.json"),
                serde_json::to_vec(&json!({"elevation_deg": out.elevation_estimate_deg}))
                    .unwrap_or_default(),
            )?;
            let flat: Vec<f64> = out.matches.iter().flatten().copied().collect();
            emit(
                &format!("{dir}.matches.npy"),
                write_npy_f64(&[out.matches.len(), 5], &flat),
            )?;
            let m = out.cam_from_mesh;
            let r = m.isometry.rotation.matrix();
            let r_rows: Vec<[f64; 3]> = (0..3).map(|i| [r[(i, 0)], r[(i, 1)], r[(i, 2)]]).collect();
            let c = out.cam_from_canonical;
            let rc = c.isometry.rotation.matrix();
            let rc_rows: Vec<[f64; 3]> = (0..3)
                .map(|i| [rc[(i, 0)], rc[(i, 1)], rc[(i, 2)]])
                .collect();
            object_truth.push(json!({
                "annotation_id": annotation_id,
                "category": object.blueprint.name,
                "cam_from_mesh": {"scale": m.scaling(), "R": r_rows,
                                  "t": [m.isometry.translation.x, m.isometry.translation.y, m.isometry.translation.z]},
                "cam_from_canonical": {"scale": c.scaling(), "R": rc_rows,
                                       "t": [c.isometry.translation.x, c.isometry.translation.y, c.isometry.translation.z]},
                "renorm_center": [out.renorm_center.x, out.renorm_center.y, out.renorm_center.z],
                "renorm_scale": out.renorm_scale,
                "heading_deg": out.heading_deg, "stretch_axis": out.stretch_axis, "stretch": out.stretch,
                "elevation_true_deg": out.elevation_true_deg, "elevation_estimate_deg": out.elevation_estimate_deg,
                "matches": out.matches.len(), "outliers": out.outliers, "visibility": a_visibility(area, rendered.amodal_areas[k]),
            }));
            summary.objects += 1;
        }
        truth_images.push(json!({
            "image_id": image_id, "file_name": format!("{stem}.jpg"),
            "relative_depth_scale": depth.errors.relative_scale, "metric_depth_scale": depth.errors.metric_scale,
            "focal_scale": depth.errors.focal_scale,
            "camera_height_m": scene.camera_height_m, "pitch_deg": scene.pitch_deg, "roll_deg": scene.roll_deg,
            "objects": object_truth,
        }));
        c3_images.push(c3_image);
        summary.images += 1;
    }
    let coco_categories: Vec<serde_json::Value> = used_categories
        .iter()
        .filter_map(|&id| categories::by_coco_id(id))
        .map(|c| json!({"id": c.coco_id, "name": c.name, "supercategory": c.supercategory}))
        .collect();
    let c3_categories: Vec<serde_json::Value> = used_categories
        .iter()
        .filter_map(|&id| categories::by_coco_id(id))
        .map(|c| json!({"id": c.omni3d_id, "name": c.name, "supercategory": c.supercategory}))
        .collect();
    let instances = json!({
        "info": {"description": format!("la3d synthetic world, profile {}, seed {}", options.profile.name(), options.seed)},
        "images": coco_images, "annotations": coco_annotations, "categories": coco_categories,
    });
    emit(
        "instances.json",
        serde_json::to_vec(&instances).unwrap_or_default(),
    )?;
    let gt = json!({
        "info": {"id": categories::COCO3D_DATASET_ID_VAL, "source": "la3d synth", "name": "la3d synthetic",
                 "split": "val", "version": "1", "url": ""},
        "images": c3_images, "categories": c3_categories, "annotations": c3_annotations,
    });
    emit(
        "coco3d_gt.json",
        serde_json::to_vec(&gt).unwrap_or_default(),
    )?;
    let truth = json!({
        "profile": options.profile.name(), "seed": options.seed, "errors": format!("{errors:?}"),
        "images": truth_images,
    });
    emit(
        "synth_truth.json",
        serde_json::to_vec(&truth).unwrap_or_default(),
    )?;
    Ok(summary)
}

/// Visible over amodal area (1 for an unoccluded, uncut object).
fn a_visibility(visible: u64, amodal: u64) -> f64 {
    (visible as f64 / amodal.max(1) as f64).min(1.0)
}

/// Omni3D's truncation: the fraction of the projected box outside the image (-1 unknown).
fn truncation(proj: &[f64; 4], trunc: &[f64; 4]) -> f64 {
    let area = |b: &[f64; 4]| (b[2] - b[0]).max(0.0) * (b[3] - b[1]).max(0.0);
    if proj[0] == -1.0 && proj[2] == -1.0 {
        return -1.0;
    }
    let full = area(proj);
    if full <= 0.0 {
        return -1.0;
    }
    let inside = if trunc[0] == -1.0 && trunc[2] == -1.0 {
        0.0
    } else {
        area(trunc)
    };
    (1.0 - inside / full).clamp(0.0, 1.0)
}

/// Counts of what was generated.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GenerationSummary {
    pub images: usize,
    pub objects: usize,
    /// Objects placed but not visible at all (fully occluded or outside the view).
    pub hidden_objects: usize,
}
