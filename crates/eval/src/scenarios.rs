//! Seeded synthetic ground truth and predictions with known quality, for tests and the
//! evaluation benchmark. Truth is drawn directly; predictions are perturbed copies.

use la3d_formats::categories::CATEGORIES;
use la3d_formats::coco3d::{
    annotation_from_box, AnnotationSource, Category, Coco3dFile, Image, Info, Omni3dPrediction,
    Predictions,
};
use la3d_geometry::{Box3D, Point3, Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A COCO3D-like ground-truth file: `images` images of 640x480 with `per_image` boxes
/// each, on the floor in front of the camera, over the first `n_categories` categories.
pub fn ground_truth(images: usize, per_image: usize, n_categories: usize, seed: u64) -> Coco3dFile {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let cats = &CATEGORIES[..n_categories.min(CATEGORIES.len())];
    let mut file = Coco3dFile {
        info: Info {
            id: 22,
            source: "synthetic".into(),
            name: "la3d synthetic".into(),
            split: "val".into(),
            version: "1".into(),
            url: String::new(),
        },
        images: Vec::with_capacity(images),
        categories: cats
            .iter()
            .map(|c| Category {
                id: u64::from(c.omni3d_id),
                name: c.name.to_string(),
                supercategory: c.supercategory.to_string(),
            })
            .collect(),
        annotations: Vec::with_capacity(images * per_image),
    };
    for i in 0..images {
        let image = Image {
            id: 1_000_000 + i as u64,
            dataset_id: 22,
            width: 640,
            height: 480,
            file_path: format!("val/{i}.jpg"),
            k: [[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]],
            src_90_rotate: 0,
            src_flagged: false,
            coco_image_id: Some(i as u64),
        };
        for _ in 0..per_image {
            let category = &cats[rng.gen_range(0..cats.len())];
            // Sizes up to a bus, so that far boxes are tall enough in the image to count.
            let h = (rng.gen_range(0.5f64.ln()..5.0f64.ln())).exp();
            let dims = [h * rng.gen_range(0.3..1.2), h, h * rng.gen_range(0.3..2.0)];
            let z = (rng.gen_range(3.0f64.ln()..60.0f64.ln())).exp();
            let center = Point3::new(rng.gen_range(-0.3..0.3) * z, 1.5 - h / 2.0, z);
            let b = Box3D::new(
                center,
                dims,
                Rotation3::from_axis_angle(
                    &Vector3::y_axis(),
                    rng.gen_range(-std::f64::consts::PI..std::f64::consts::PI),
                ),
            )
            .unwrap_or_else(|_| unreachable!("dimensions are positive by construction"));
            let src = AnnotationSource {
                id: 100_000_000 + file.annotations.len() as u64,
                image: &image,
                category,
                coco_bbox_xywh: None,
                coco_annotation_id: None,
                score: None,
                diagnostics: None,
            };
            if let Ok(mut a) = annotation_from_box(&src, &b) {
                a.bbox2D_tight = a.bbox2D_proj;
                file.annotations.push(a);
            }
        }
        file.images.push(image);
    }
    file
}

/// A prediction that is exactly the annotation's box, with the given score.
pub fn prediction_from_annotation(
    a: &la3d_formats::coco3d::Annotation,
    score: f64,
) -> Omni3dPrediction {
    let b = a.bbox2D_proj;
    Omni3dPrediction {
        image_id: a.image_id,
        category_id: a.category_id,
        bbox: Some([b[0], b[1], b[2] - b[0], b[3] - b[1]]),
        score,
        bbox3D: a.bbox3D_cam,
        center_cam: a.center_cam,
        dimensions: a.dimensions,
        pose: a.R_cam,
        depth: None,
    }
}

/// `per_gt` predictions per ground-truth box: the first a jittered copy (centre noise
/// proportional to depth, size and yaw noise) with a high score, the rest false positives
/// of the same category elsewhere in the image with lower scores.
pub fn predictions(gt: &Coco3dFile, per_gt: usize, noise: f64, seed: u64) -> Predictions {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(gt.annotations.len() * per_gt);
    for a in &gt.annotations {
        for k in 0..per_gt {
            let c = a.center_cam.unwrap_or([0.0, 0.0, 5.0]);
            let d = a.dimensions.unwrap_or([1.0; 3]);
            let (center, dims, score) = if k == 0 {
                let z = c[2];
                (
                    Point3::new(
                        c[0] + rng.gen_range(-noise..noise) * z * 0.1,
                        c[1],
                        z * (1.0 + rng.gen_range(-noise..noise)),
                    ),
                    d.map(|v| v * (1.0 + rng.gen_range(-noise..noise))),
                    rng.gen_range(0.5..1.0),
                )
            } else {
                let z = (rng.gen_range(3.0f64.ln()..50.0f64.ln())).exp();
                (
                    Point3::new(rng.gen_range(-0.3..0.3) * z, c[1], z),
                    d,
                    rng.gen_range(0.0..0.6),
                )
            };
            let yaw = rng.gen_range(-noise..noise);
            let r = la3d_formats::coco3d::rotation_of(a).unwrap_or_else(Rotation3::identity);
            let b = Box3D::new(
                center,
                dims,
                Rotation3::from_axis_angle(&Vector3::y_axis(), yaw) * r,
            )
            .unwrap_or_else(|_| unreachable!("dimensions are positive by construction"));
            let corners = b.corners();
            out.push(Omni3dPrediction {
                image_id: a.image_id,
                category_id: a.category_id,
                bbox: Some([
                    a.bbox2D_proj[0],
                    a.bbox2D_proj[1],
                    a.bbox2D_proj[2] - a.bbox2D_proj[0],
                    a.bbox2D_proj[3] - a.bbox2D_proj[1],
                ]),
                score,
                bbox3D: corners.map(|p| [p.x, p.y, p.z]),
                center_cam: Some([center.x, center.y, center.z]),
                dimensions: Some(dims),
                pose: None,
                depth: Some(b.mean_corner_depth_m()),
            });
        }
    }
    Predictions::List(out)
}
