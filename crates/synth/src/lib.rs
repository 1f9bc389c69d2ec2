//! A synthetic world with known 3D truth: COCO-style datasets of rendered scenes, their
//! ground-truth COCO3D boxes, and what the pipeline's models would return for them.
//!
//! Generation is pure and seeded: every file is handed to a sink as bytes, so the same
//! seed gives byte-identical output and the caller decides where files go.

pub mod catalogue;
pub mod scene;

use la3d_formats::categories;
use la3d_formats::coco3d::{annotation_from_box, AnnotationSource, Image as Coco3dImage};
use la3d_formats::npy::write_npy_f32;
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
    #[error("profile '{0}' is not available yet: only 'clean' model outputs are generated")]
    ProfileUnavailable(String),
    #[error("encoding {file}: {message}")]
    Encode { file: String, message: String },
    #[error("writing {file}: {message}")]
    Sink { file: String, message: String },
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

/// Receives each generated file: its path relative to the output folder, and its bytes.
pub type FileSink<'a> = dyn FnMut(&str, Vec<u8>) -> Result<(), String> + 'a;

/// A seed for image `index` that does not depend on how many images are generated.
fn image_seed(seed: u64, index: usize) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (index as u64).wrapping_mul(0xD1B5_4A32_D192_ED03)
}

/// Generates the dataset, handing each file (relative path, bytes) to `sink`:
/// `images/<stem>.jpg`, `instances.json` (COCO, compressed-RLE visible masks),
/// `coco3d_gt.json` (ground truth) and `artifacts/<stem>/...` (the pipeline's artifacts
/// layout: `cam_params.json`, `depth_map.npy`, `objects/<annotation id>.glb`).
pub fn generate(
    options: &SynthOptions,
    sink: &mut FileSink,
) -> Result<GenerationSummary, SynthError> {
    if options.profile != Profile::Clean {
        return Err(SynthError::ProfileUnavailable(
            options.profile.name().to_string(),
        ));
    }
    if options.cameras.is_empty() {
        return Err(SynthError::NoCameras);
    }
    let mut emit = |file: &str, bytes: Vec<u8>| {
        sink(file, bytes).map_err(|message| SynthError::Sink {
            file: file.to_string(),
            message,
        })
    };
    let mut coco_images = Vec::new();
    let mut coco_annotations = Vec::new();
    let mut c3_images = Vec::new();
    let mut c3_annotations = Vec::new();
    let mut used_categories = std::collections::BTreeSet::new();
    let mut summary = GenerationSummary::default();
    for index in 0..options.images {
        let mut rng = ChaCha8Rng::seed_from_u64(image_seed(options.seed, index));
        let model = options.cameras[rand::Rng::gen_range(&mut rng, 0..options.cameras.len())];
        let scene = sample_scene(&mut rng, &model);
        let rendered = render_scene(&scene);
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
        emit(
            &format!("artifacts/{stem}/cam_params.json"),
            serde_json::to_vec(&json!({"K": scene.camera.k_rows(), "W": w, "H": h}))
                .unwrap_or_default(),
        )?;
        emit(
            &format!("artifacts/{stem}/depth_map.npy"),
            write_npy_f32(&[h as usize, w as usize], &rendered.depth.values_m),
        )?;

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
            let amodal = rendered.amodal_areas[k].max(1);
            a.visibility = (area as f64 / amodal as f64).min(1.0);
            c3_annotations.push(a);
            // The canonical mesh an image-to-3D model returns: +Y up, centred on its
            // bounding box and normalised to a unit cube.
            let (lo, hi) = object.mesh.bounds().unwrap_or_default();
            let center = (lo.coords + hi.coords) / 2.0;
            let scale = (hi - lo).max().max(f64::MIN_POSITIVE);
            let canonical = object
                .mesh
                .map_positions(|p| la3d_geometry::Point3::from((p.coords - center) / scale));
            emit(
                &format!("artifacts/{stem}/objects/{annotation_id}.glb"),
                mesh_to_glb(&canonical),
            )?;
            summary.objects += 1;
        }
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
    Ok(summary)
}

/// Counts of what was generated.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GenerationSummary {
    pub images: usize,
    pub objects: usize,
    /// Objects placed but not visible at all (fully occluded or outside the view).
    pub hidden_objects: usize,
}
