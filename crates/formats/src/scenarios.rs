//! Seeded synthetic COCO files for benchmarks: the size and shape of COCO train2017
//! (about 7 annotations per image, polygons of a few dozen vertices) at any scale.

use std::fmt::Write;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A COCO instances JSON with `images` images and about `per_image` polygon annotations
/// each (`vertices` vertices per polygon, coordinates with two decimals, as COCO's).
pub fn synthetic_instances_json(
    images: usize,
    per_image: usize,
    vertices: usize,
    seed: u64,
) -> Vec<u8> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut s = String::with_capacity(images * per_image * (vertices * 14 + 200));
    s.push_str("{\"info\": {\"description\": \"synthetic\"}, \"images\": [");
    for i in 0..images {
        if i > 0 {
            s.push_str(", ");
        }
        let _ = write!(
            s,
            "{{\"id\": {}, \"file_name\": \"{:012}.jpg\", \"width\": 640, \"height\": 480, \"license\": 1}}",
            i + 1,
            i + 1
        );
    }
    s.push_str("], \"annotations\": [");
    let mut id = 0u64;
    for i in 0..images {
        for _ in 0..per_image {
            id += 1;
            if id > 1 {
                s.push_str(", ");
            }
            let (cx, cy, r) = (
                rng.gen_range(50.0..590.0),
                rng.gen_range(50.0..430.0),
                rng.gen_range(5.0..50.0),
            );
            s.push_str("{\"segmentation\": [[");
            for v in 0..vertices {
                let a = v as f64 / vertices as f64 * std::f64::consts::TAU;
                let rr = r * rng.gen_range(0.7..1.0);
                if v > 0 {
                    s.push_str(", ");
                }
                let _ = write!(s, "{:.2}, {:.2}", cx + rr * a.cos(), cy + rr * a.sin());
            }
            let _ = write!(
                s,
                "]], \"area\": {:.2}, \"iscrowd\": 0, \"image_id\": {}, \"bbox\": [{:.2}, {:.2}, {:.2}, {:.2}], \"category_id\": {}, \"id\": {}}}",
                3.0 * r * r,
                i + 1,
                cx - r,
                cy - r,
                2.0 * r,
                2.0 * r,
                rng.gen_range(1..=90),
                id
            );
        }
    }
    s.push_str("], \"categories\": [");
    for c in 1..=90 {
        if c > 1 {
            s.push_str(", ");
        }
        let _ = write!(
            s,
            "{{\"supercategory\": \"thing\", \"id\": {c}, \"name\": \"class {c}\"}}"
        );
    }
    s.push_str("]}");
    s.into_bytes()
}

/// A COCO instances JSON of one `width` x `height` image and one annotation whose
/// `segmentation` is the JSON text given (the fuzz target's wrapper around a segmentation).
pub fn one_annotation_instances(width: u32, height: u32, segmentation_json: &str) -> String {
    format!(
        "{{\"images\": [{{\"id\": 1, \"file_name\": \"a.jpg\", \"width\": {width}, \"height\": {height}}}], \
         \"categories\": [{{\"id\": 1, \"name\": \"chair\"}}], \
         \"annotations\": [{{\"id\": 1, \"image_id\": 1, \"category_id\": 1, \"bbox\": [0, 0, 1, 1], \
         \"area\": 1, \"iscrowd\": 0, \"segmentation\": {segmentation_json}}}]}}"
    )
}
