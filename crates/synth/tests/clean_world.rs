//! The clean synthetic world against its own truth, through la3d's readers.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::collections::BTreeMap;

use common::cameras;
use la3d_formats::coco::parse_instances;
use la3d_formats::coco3d::{parse_coco3d, projected_bbox, read_box};
use la3d_formats::mask::decode_segmentation;
use la3d_formats::npy::read_npy;
use la3d_geometry::mesh::{mesh_from_gltf, no_external_resources};
use la3d_geometry::{PinholeCamera, Point2, Point3};
use la3d_synth::scene::{render_scene, sample_scene};
use la3d_synth::Profile;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn run(images: usize, seed: u64) -> BTreeMap<String, Vec<u8>> {
    common::run(images, seed, Profile::Clean)
}

fn iou_xyxy(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let i = w * h;
    i / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - i)
}

/// The embedded table is the shared file's numbers, exactly and in order, so the world
/// drawn without `--cameras` is the one drawn from the file.
#[test]
fn the_embedded_camera_table_is_the_reference_file() {
    assert_eq!(la3d_synth::coco3d_val_cameras(), cameras());
}

#[test]
fn same_seed_same_bytes() {
    let a = run(4, 9);
    let b = run(4, 9);
    assert_eq!(a, b);
    let c = run(4, 10);
    assert_ne!(a.get("instances.json"), c.get("instances.json"));
}

#[test]
fn files_read_back_and_truth_lies_on_the_masks() {
    let files = run(150, 3);
    let coco = parse_instances("instances.json", &files["instances.json"]).unwrap();
    let gt = parse_coco3d("coco3d_gt.json", &files["coco3d_gt.json"]).unwrap();
    assert_eq!(coco.annotations.len(), gt.annotations.len());
    assert!(
        gt.annotations.len() >= 16,
        "too few objects: {}",
        gt.annotations.len()
    );
    let mut disagreements = Vec::new();
    let mut checked = 0;
    for (coco_ann, a) in coco.annotations.iter().zip(&gt.annotations) {
        assert_eq!(a.coco_annotation_id, Some(coco_ann.id));
        assert!(
            (0.0..=1.0).contains(&a.truncation),
            "annotation {}: truncation {}",
            a.id,
            a.truncation
        );
        let inside = a.bbox2D_proj == a.bbox2D_trunc;
        assert_eq!(inside, a.truncation == 0.0, "annotation {}", a.id);
        read_box(
            a.id,
            &a.bbox3D_cam,
            a.center_cam,
            a.dimensions,
            a.R_cam,
            &mut disagreements,
        );
        let image = gt.images.iter().find(|i| i.id == a.image_id).unwrap();
        let coco_image = coco
            .images
            .iter()
            .find(|i| i.id == coco_ann.image_id)
            .unwrap();
        let rle = decode_segmentation(
            coco_ann.segmentation.as_ref().unwrap(),
            coco_image.height,
            coco_image.width,
        )
        .unwrap();
        assert_eq!(rle.area() as f64, coco_ann.area);
        let mb = rle.bbox_xywh();
        assert_eq!(mb.to_vec(), coco_ann.bbox);
        // Unoccluded objects away from the border: the mask lies inside the projected box,
        // and for box-shaped classes it fills it (for round shapes a tight 3D box's
        // corners project well outside the silhouette: a sphere's box, seen along a
        // diagonal, projects 1.7 times wider than the sphere).
        let touches_border = mb[0] <= 0.0
            || mb[1] <= 0.0
            || mb[0] + mb[2] >= f64::from(image.width)
            || mb[1] + mb[3] >= f64::from(image.height);
        if a.visibility > 0.999 && !touches_border {
            let cam = PinholeCamera::from_k(image.k, image.width, image.height).unwrap();
            let corners = la3d_formats::coco3d::corners_of(&a.bbox3D_cam);
            let proj = projected_bbox(&cam, &corners).unwrap();
            let mask_box = [
                mb[0] - 0.5,
                mb[1] - 0.5,
                mb[0] + mb[2] - 0.5,
                mb[1] + mb[3] - 0.5,
            ];
            let inside = mask_box[0] >= proj[0] - 1.0
                && mask_box[1] >= proj[1] - 1.0
                && mask_box[2] <= proj[2] + 1.0
                && mask_box[3] <= proj[3] + 1.0;
            assert!(
                inside,
                "annotation {} ({}): mask {mask_box:?} outside projected {proj:?}",
                a.id, a.category_name
            );
            if ["bus", "refrigerator"].contains(&a.category_name.as_str()) {
                let iou = iou_xyxy(&proj, &mask_box);
                assert!(
                    iou > 0.9,
                    "annotation {} ({}): 2D IoU {iou}, projected {proj:?}, mask {mask_box:?}",
                    a.id,
                    a.category_name
                );
                checked += 1;
            }
        }
    }
    assert!(disagreements.is_empty(), "{disagreements:?}");
    assert!(
        checked >= 5,
        "only {checked} unoccluded box-shaped objects checked"
    );
}

/// Distance from a point to a triangle (Ericson's closest-point construction).
fn point_triangle_distance(
    p: &Point3<f64>,
    a: &Point3<f64>,
    b: &Point3<f64>,
    c: &Point3<f64>,
) -> f64 {
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(&ap), ac.dot(&ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return (p - a).norm();
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(&bp), ac.dot(&bp));
    if d3 >= 0.0 && d4 <= d3 {
        return (p - b).norm();
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return (p - (a + ab * v)).norm();
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(&cp), ac.dot(&cp));
    if d6 >= 0.0 && d5 <= d6 {
        return (p - c).norm();
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return (p - (a + ac * w)).norm();
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return (p - (b + (c - b) * w)).norm();
    }
    let denom = 1.0 / (va + vb + vc);
    let (v, w) = (vb * denom, vc * denom);
    (p - (a + ab * v + ac * w)).norm()
}

#[test]
fn coco_masks_decode_to_the_rendered_ones() {
    let options = common::options(6, 8, Profile::Clean);
    let files = run(6, 8);
    let coco = parse_instances("instances.json", &files["instances.json"]).unwrap();
    let mut compared = 0;
    for (index, image) in coco.images.iter().enumerate() {
        let (_, rendered, _) = la3d_synth::image_scene(&options, index);
        let visible: Vec<_> = rendered
            .visible_masks
            .iter()
            .filter(|m| m.area() > 0)
            .collect();
        let anns: Vec<_> = coco
            .annotations
            .iter()
            .filter(|a| a.image_id == image.id)
            .collect();
        assert_eq!(visible.len(), anns.len());
        for (mask, a) in visible.iter().zip(anns) {
            let decoded =
                decode_segmentation(a.segmentation.as_ref().unwrap(), image.height, image.width)
                    .unwrap()
                    .to_mask();
            assert_eq!(&decoded, *mask, "annotation {}", a.id);
            compared += 1;
        }
    }
    assert!(compared >= 6);
}

#[test]
fn the_depth_map_unprojects_onto_the_meshes() {
    let seed = 5;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let models = cameras();
    let mut errors = Vec::new();
    for _ in 0..4 {
        let model = models[rand::Rng::gen_range(&mut rng, 0..models.len())];
        let scene = sample_scene(&mut rng, &model);
        let rendered = render_scene(&scene);
        for (o, mask) in scene.objects.iter().zip(&rendered.visible_masks) {
            let obj_from_cam = o.cam_from_obj.inverse();
            let pixels: Vec<usize> = mask
                .bits
                .iter()
                .enumerate()
                .filter(|(_, b)| **b)
                .map(|(i, _)| i)
                .collect();
            for &i in pixels.iter().step_by((pixels.len() / 40).max(1)) {
                let (col, row) = (
                    (i % mask.width as usize) as f64,
                    (i / mask.width as usize) as f64,
                );
                let Some(z) = rendered
                    .depth
                    .values_m
                    .get(i)
                    .copied()
                    .filter(|z| z.is_finite())
                else {
                    continue;
                };
                let p = obj_from_cam * scene.camera.unproject(&Point2::new(col, row), f64::from(z));
                let d = o
                    .mesh
                    .triangles
                    .iter()
                    .map(|t| {
                        let [a, b, c] = t.map(|k| o.mesh.positions[k as usize]);
                        point_triangle_distance(&p, &a, &b, &c)
                    })
                    .fold(f64::INFINITY, f64::min);
                errors.push(d);
            }
        }
    }
    assert!(errors.len() > 100, "{} samples", errors.len());
    errors.sort_by(f64::total_cmp);
    let median = errors[errors.len() / 2];
    eprintln!(
        "seed {seed}: {} pixels, median distance to the mesh {median:e} m",
        errors.len()
    );
    assert!(median < 1e-3, "median {median}");
}

#[test]
fn artifacts_follow_the_pipeline_layout() {
    let files = run(3, 4);
    let gt = parse_coco3d("coco3d_gt.json", &files["coco3d_gt.json"]).unwrap();
    for (k, image) in gt.images.iter().enumerate() {
        let stem = format!("{:06}", k + 1);
        let params: serde_json::Value =
            serde_json::from_slice(&files[&format!("artifacts/{stem}/cam_params.json")]).unwrap();
        assert_eq!(params["W"], image.width);
        assert_eq!(params["K"][0][0].as_f64().unwrap(), image.k[0][0]);
        let depth = read_npy(&files[&format!("artifacts/{stem}/depth_map.npy")]).unwrap();
        assert_eq!(
            depth.shape,
            vec![image.height as usize, image.width as usize]
        );
        assert!(files.contains_key(&format!("images/{stem}.jpg")));
    }
    for a in &gt.annotations {
        let k = (a.image_id - gt.images[0].id) as usize;
        let name = format!(
            "artifacts/{:06}/objects/{}.glb",
            k + 1,
            a.coco_annotation_id.unwrap()
        );
        let mesh = mesh_from_gltf(&files[&name], &no_external_resources).unwrap();
        let (lo, hi) = mesh.bounds().unwrap();
        // Centred and normalised to a unit cube.
        assert!(((hi - lo).max() - 1.0).abs() < 1e-6);
        assert!(((lo.coords + hi.coords) / 2.0).norm() < 1e-6);
    }
}
