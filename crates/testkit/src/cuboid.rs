//! A scene whose truth is built here, not by the labeler: a cuboid coloured by its
//! surface position at a known pose, drawn by the rasteriser (unlit, so its colours are
//! the same from every view), with its image, depth, camera and COCO mask on disk. And a
//! dense matcher that pairs pixels of nearly the same colour: real matching, if simple,
//! for the pose stage's matcher path.

use std::collections::HashMap;
use std::path::Path;

use la3d_formats::coco::{parse_instances, Dataset};
use la3d_formats::mask::Mask;
use la3d_geometry::frames::{opencv_from_yup, Similarity3};
use la3d_geometry::mesh::{box_mesh, TriangleMesh};
use la3d_geometry::raster::{render, RenderOptions};
use la3d_geometry::{Box3D, DepthMap, PinholeCamera, Point3, Rotation3, Vector3};
use la3d_models::{PixelMatch, RgbImage};
use nalgebra::Translation3;

/// `[x, y, z]` extents of the cuboid in its own frame (+Y up), metres.
pub const CUBOID_SIZE_M: [f64; 3] = [1.2, 0.8, 0.6];

/// The cuboid, each vertex coloured by its position (one channel per axis, 0.1-0.9).
pub fn coloured_cuboid() -> TriangleMesh {
    let half = Vector3::new(CUBOID_SIZE_M[0], CUBOID_SIZE_M[1], CUBOID_SIZE_M[2]) / 2.0;
    let mut mesh = box_mesh(half);
    let colors = mesh
        .positions
        .iter()
        .map(|p| {
            let c = |i: usize| (0.1 + 0.8 * (p[i] + half[i]) / (2.0 * half[i])) as f32;
            [c(0), c(1), c(2)]
        })
        .collect();
    mesh.colors = Some(colors);
    mesh
}

/// Standing upright, turned by `yaw_deg` about its up axis, seen from `elevation_deg`
/// above (the pipeline's convention), its centre at `center_in_cam`.
pub fn cuboid_pose(yaw_deg: f64, elevation_deg: f64, center_in_cam: Vector3<f64>) -> Similarity3 {
    let rotation = Rotation3::from_axis_angle(&Vector3::x_axis(), -elevation_deg.to_radians())
        * Rotation3::from_axis_angle(&Vector3::y_axis(), yaw_deg.to_radians())
        * opencv_from_yup();
    Similarity3::from_parts(Translation3::from(center_in_cam), rotation, 1.0)
}

pub struct CuboidScene {
    pub camera: PinholeCamera,
    pub depth: DepthMap,
    pub image: RgbImage,
    /// The cuboid's own box: centre, `[w, h, l]` along its z, y, x, rotation.
    pub truth: Box3D,
}

/// Writes `images/scene.png`, `artifacts/scene/{cam_params.json, depth_map.npy}` and
/// `instances.json` (one `chair` annotation, id 7) under `dir`.
pub fn write_cuboid_scene(dir: &Path, pose: &Similarity3) -> (Dataset, CuboidScene) {
    let camera = PinholeCamera::new(600.0, 600.0, 319.5, 239.5, 640, 480).expect("a camera");
    let r = render(&coloured_cuboid(), &camera, pose, &RenderOptions::default());
    let rgb = r.rgb.clone().unwrap_or_default();
    // A grey background, unlike the renders' black, as in a photo.
    let image = RgbImage::from_fn(640, 480, |x, y| {
        let i = (y * 640 + x) as usize;
        image::Rgb(if r.mask[i] { rgb[i] } else { [90, 90, 90] })
    });
    let write = |rel: &str, bytes: &[u8]| {
        let path = dir.join(rel);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).unwrap_or_else(|e| panic!("{}: {e}", parent.display()));
        }
        std::fs::write(&path, bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    };
    let mut png = std::io::Cursor::new(Vec::new());
    image
        .write_to(&mut png, image::ImageFormat::Png)
        .expect("PNG encoding in memory");
    write("images/scene.png", png.get_ref());
    write(
        "artifacts/scene/cam_params.json",
        serde_json::json!({"K": camera.k_rows(), "W": 640, "H": 480})
            .to_string()
            .as_bytes(),
    );
    write(
        "artifacts/scene/depth_map.npy",
        &la3d_formats::npy::write_npy_f32(&[480, 640], &r.depth.values_m),
    );
    let mask = Mask::new(480, 640, r.mask.clone()).expect("a mask of the image's size");
    let rle = mask.to_run_length();
    let coco = serde_json::json!({
        "images": [{"id": 1, "file_name": "scene.png", "width": 640, "height": 480}],
        "categories": [{"id": 62, "name": "chair"}],
        "annotations": [{"id": 7, "image_id": 1, "category_id": 62, "iscrowd": 0,
            "area": rle.area(), "bbox": rle.bbox_xywh(),
            "segmentation": {"size": [480, 640], "counts": rle.to_compressed_string()}}],
    })
    .to_string();
    write("instances.json", coco.as_bytes());
    let dataset = parse_instances("instances.json", coco.as_bytes()).expect("the COCO file");
    let center = pose.isometry.translation.vector;
    let truth = Box3D::new(
        Point3::from(center),
        [CUBOID_SIZE_M[2], CUBOID_SIZE_M[1], CUBOID_SIZE_M[0]],
        pose.isometry.rotation,
    )
    .expect("the cuboid's box");
    (
        dataset,
        CuboidScene {
            camera,
            depth: r.depth,
            image,
            truth,
        },
    )
}

type Cell = (u8, u8, u8);

/// Each query pixel on an 8-pixel grid paired with the reference pixels of nearly its
/// colour (their mean position); black is background, pure white is painted-over.
pub fn colour_matches(query: &RgbImage, reference: &RgbImage) -> Vec<PixelMatch> {
    let key = |p: [u8; 3]| -> Cell { (p[0] / 6, p[1] / 6, p[2] / 6) };
    let mut cells: HashMap<Cell, Vec<(u32, u32, [u8; 3])>> = HashMap::new();
    for (x, y, p) in reference.enumerate_pixels() {
        if p.0 != [0, 0, 0] {
            cells.entry(key(p.0)).or_default().push((x, y, p.0));
        }
    }
    let mut out = Vec::new();
    for y in (0..query.height()).step_by(8) {
        for x in (0..query.width()).step_by(8) {
            let q = query.get_pixel(x, y).0;
            if q == [0, 0, 0] || q == [255, 255, 255] {
                continue;
            }
            let Some(candidates) = cells.get(&key(q)) else {
                continue;
            };
            let close: Vec<&(u32, u32, [u8; 3])> = candidates
                .iter()
                .filter(|c| c.2.iter().zip(&q).all(|(a, b)| a.abs_diff(*b) <= 2))
                .collect();
            // Many far-apart pixels of one colour are no match at all.
            if close.is_empty() || close.len() > 400 {
                continue;
            }
            let n = close.len() as f64;
            out.push(PixelMatch {
                query_px: [f64::from(x), f64::from(y)],
                reference_px: [
                    close.iter().map(|c| f64::from(c.0)).sum::<f64>() / n,
                    close.iter().map(|c| f64::from(c.1)).sum::<f64>() / n,
                ],
            });
        }
    }
    out
}

/// The image-to-3D double: the cuboid in its own frame, `scale` times its size and moved
/// by `offset` (image-to-3D meshes come normalised, not metric); keeps every crop shown.
pub struct CuboidMesh {
    pub scale: f64,
    pub offset: Vector3<f64>,
    pub crops: std::sync::Mutex<Vec<la3d_models::RgbaImage>>,
}

impl CuboidMesh {
    pub fn new(scale: f64, offset: Vector3<f64>) -> Self {
        Self {
            scale,
            offset,
            crops: std::sync::Mutex::new(Vec::new()),
        }
    }
}

impl la3d_models::ImageTo3dModel for CuboidMesh {
    fn mesh_glb(&self, crop: &la3d_models::RgbaImage) -> Result<Vec<u8>, la3d_models::ModelError> {
        if let Ok(mut crops) = self.crops.lock() {
            crops.push(crop.clone());
        }
        let mesh =
            coloured_cuboid().map_positions(|p| Point3::from(p.coords * self.scale + self.offset));
        Ok(la3d_geometry::mesh::mesh_to_glb(&mesh))
    }
}

/// The elevation double: always the same angle, degrees.
pub struct FixedElevation(pub f64);

impl la3d_models::ElevationModel for FixedElevation {
    fn elevation_deg(&self, _: &la3d_models::RgbaImage) -> Result<f64, la3d_models::ModelError> {
        Ok(self.0)
    }
}

/// [`colour_matches`] as a matcher model, counting its calls.
#[derive(Default)]
pub struct ColourMatcher {
    pub calls: std::sync::atomic::AtomicUsize,
}

impl la3d_models::MatcherModel for ColourMatcher {
    fn matches(
        &self,
        query: &RgbImage,
        reference: &RgbImage,
    ) -> Result<Vec<PixelMatch>, la3d_models::ModelError> {
        self.calls.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        Ok(colour_matches(query, reference))
    }
}

/// The scene and object stages on the cuboid scene's one object (`chair`, annotation 7).
pub fn label_cuboid(
    sources: &la3d_pipeline::jobs::Sources,
    coco: &Dataset,
    config: &la3d_pipeline::PipelineConfig,
) -> la3d_pipeline::jobs::ObjectOutcome {
    use la3d_pipeline::jobs::{coco3d_image, run_object, run_scene, ObjectTask};
    let image = &coco.images[0];
    let (scene, _) = run_scene(sources, image, config).unwrap_or_else(|e| panic!("scene: {e}"));
    let c3 = coco3d_image(0, image, &scene.camera);
    let task = ObjectTask {
        image,
        coco3d_image: &c3,
        annotation: &coco.annotations[0],
        category_name: "chair",
        visibility: None,
    };
    run_object(
        sources,
        &scene,
        &task,
        &la3d_formats::selection::SelectionRules::default(),
        config,
    )
    .unwrap_or_else(|e| panic!("object: {e}"))
}
