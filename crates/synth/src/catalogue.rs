//! Procedural objects for the synthetic world: a mesh from recognisable parts per COCO
//! category, with the size spread a real class has.
//!
//! Meshes are built in the object's own frame: +Y up (as image-to-3D models return them),
//! origin at the centre of the footprint on the ground, x along the object's length.

use la3d_geometry::mesh::{Material, TriangleMesh};
use la3d_geometry::{Point3, Vector3};
use rand::Rng;

/// A size mode of a class: weight and ranges of length (x), height (y), width (z), metres.
#[derive(Debug, Clone, Copy)]
pub struct SizeMode {
    pub weight: f64,
    pub length: [f64; 2],
    pub height: [f64; 2],
    pub width: [f64; 2],
}

const fn mode(weight: f64, length: [f64; 2], height: [f64; 2], width: [f64; 2]) -> SizeMode {
    SizeMode {
        weight,
        length,
        height,
        width,
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Shape {
    Person,
    Car,
    Bus,
    Truck,
    Boat,
    Bicycle,
    Chair,
    Couch,
    Bed,
    Table,
    Bench,
    Tv,
    Laptop,
    Refrigerator,
    Quadruped,
    Elephant,
    Suitcase,
    Hydrant,
    Bin,
}

/// One class of the catalogue.
#[derive(Debug, Clone, Copy)]
pub struct Blueprint {
    /// COCO category name.
    pub name: &'static str,
    shape: Shape,
    /// Base colours the parts take turns at.
    colors: [[f32; 3]; 3],
    pub sizes: &'static [SizeMode],
}

/// Twenty-one classes; several have nearly square footprints (fire hydrant, chair, dining
/// table, suitcase, potted-plant-like bin), because real classes do.
pub const CATALOGUE: &[Blueprint] = &[
    Blueprint {
        name: "person",
        shape: Shape::Person,
        colors: [[0.8, 0.6, 0.5], [0.2, 0.3, 0.6], [0.3, 0.3, 0.3]],
        sizes: &[
            mode(0.3, [0.25, 0.4], [1.0, 1.4], [0.15, 0.25]),
            mode(0.7, [0.4, 0.55], [1.5, 1.95], [0.22, 0.32]),
        ],
    },
    Blueprint {
        name: "car",
        shape: Shape::Car,
        colors: [[0.7, 0.1, 0.1], [0.2, 0.2, 0.25], [0.05, 0.05, 0.05]],
        sizes: &[mode(1.0, [3.6, 5.0], [1.35, 1.9], [1.6, 2.0])],
    },
    Blueprint {
        name: "bus",
        shape: Shape::Bus,
        colors: [[0.9, 0.7, 0.1], [0.2, 0.3, 0.4], [0.05, 0.05, 0.05]],
        sizes: &[
            mode(0.3, [6.0, 8.0], [2.6, 3.0], [2.2, 2.5]),
            mode(0.7, [10.0, 13.0], [2.9, 3.6], [2.4, 2.6]),
        ],
    },
    Blueprint {
        name: "truck",
        shape: Shape::Truck,
        colors: [[0.2, 0.4, 0.7], [0.8, 0.8, 0.8], [0.05, 0.05, 0.05]],
        sizes: &[
            mode(0.5, [4.5, 6.0], [1.8, 2.4], [1.8, 2.1]),
            mode(0.5, [7.0, 12.0], [3.0, 4.0], [2.4, 2.6]),
        ],
    },
    Blueprint {
        name: "boat",
        shape: Shape::Boat,
        colors: [[0.9, 0.9, 0.95], [0.3, 0.2, 0.1], [0.1, 0.3, 0.6]],
        sizes: &[
            mode(0.6, [2.5, 5.0], [0.6, 1.5], [1.0, 2.0]),
            mode(0.4, [15.0, 40.0], [4.0, 10.0], [5.0, 10.0]),
        ],
    },
    Blueprint {
        name: "bicycle",
        shape: Shape::Bicycle,
        colors: [[0.1, 0.5, 0.2], [0.1, 0.1, 0.1], [0.6, 0.6, 0.6]],
        sizes: &[mode(1.0, [1.5, 1.85], [0.9, 1.1], [0.45, 0.65])],
    },
    Blueprint {
        name: "chair",
        shape: Shape::Chair,
        colors: [[0.5, 0.3, 0.15], [0.4, 0.25, 0.1], [0.6, 0.4, 0.2]],
        sizes: &[mode(1.0, [0.45, 0.6], [0.8, 1.0], [0.45, 0.58])],
    },
    Blueprint {
        name: "couch",
        shape: Shape::Couch,
        colors: [[0.3, 0.35, 0.5], [0.25, 0.3, 0.45], [0.2, 0.2, 0.2]],
        sizes: &[mode(1.0, [1.6, 2.4], [0.75, 0.95], [0.8, 1.0])],
    },
    Blueprint {
        name: "bed",
        shape: Shape::Bed,
        colors: [[0.9, 0.9, 0.85], [0.4, 0.25, 0.15], [0.6, 0.2, 0.2]],
        sizes: &[mode(1.0, [1.9, 2.2], [0.6, 1.1], [0.9, 1.9])],
    },
    Blueprint {
        name: "dining table",
        shape: Shape::Table,
        colors: [[0.55, 0.35, 0.2], [0.45, 0.3, 0.15], [0.5, 0.3, 0.2]],
        sizes: &[
            mode(0.5, [0.8, 1.1], [0.72, 0.78], [0.8, 1.1]),
            mode(0.5, [1.4, 2.2], [0.72, 0.78], [0.8, 1.0]),
        ],
    },
    Blueprint {
        name: "bench",
        shape: Shape::Bench,
        colors: [[0.45, 0.3, 0.15], [0.2, 0.2, 0.2], [0.4, 0.25, 0.1]],
        sizes: &[mode(1.0, [1.2, 2.0], [0.75, 0.9], [0.45, 0.65])],
    },
    Blueprint {
        name: "tv",
        shape: Shape::Tv,
        colors: [[0.05, 0.05, 0.08], [0.2, 0.25, 0.35], [0.1, 0.1, 0.1]],
        sizes: &[mode(1.0, [0.6, 1.5], [0.4, 0.95], [0.15, 0.3])],
    },
    Blueprint {
        name: "laptop",
        shape: Shape::Laptop,
        colors: [[0.7, 0.7, 0.72], [0.1, 0.1, 0.12], [0.5, 0.5, 0.5]],
        sizes: &[mode(1.0, [0.3, 0.4], [0.2, 0.26], [0.22, 0.3])],
    },
    Blueprint {
        name: "refrigerator",
        shape: Shape::Refrigerator,
        colors: [[0.92, 0.92, 0.92], [0.7, 0.7, 0.7], [0.3, 0.3, 0.3]],
        sizes: &[mode(1.0, [0.6, 0.9], [1.5, 1.9], [0.6, 0.75])],
    },
    Blueprint {
        name: "dog",
        shape: Shape::Quadruped,
        colors: [[0.55, 0.4, 0.25], [0.3, 0.2, 0.1], [0.1, 0.1, 0.1]],
        sizes: &[
            mode(0.5, [0.35, 0.6], [0.3, 0.45], [0.15, 0.22]),
            mode(0.5, [0.8, 1.1], [0.6, 0.85], [0.25, 0.35]),
        ],
    },
    Blueprint {
        name: "cat",
        shape: Shape::Quadruped,
        colors: [[0.6, 0.5, 0.4], [0.2, 0.2, 0.2], [0.9, 0.9, 0.9]],
        sizes: &[mode(1.0, [0.35, 0.5], [0.22, 0.3], [0.1, 0.15])],
    },
    Blueprint {
        name: "horse",
        shape: Shape::Quadruped,
        colors: [[0.4, 0.25, 0.12], [0.15, 0.1, 0.05], [0.3, 0.2, 0.1]],
        sizes: &[
            mode(0.2, [1.0, 1.5], [1.0, 1.3], [0.35, 0.45]),
            mode(0.8, [2.0, 2.5], [1.5, 1.8], [0.5, 0.65]),
        ],
    },
    Blueprint {
        name: "cow",
        shape: Shape::Quadruped,
        colors: [[0.95, 0.95, 0.95], [0.1, 0.1, 0.1], [0.8, 0.6, 0.6]],
        sizes: &[
            mode(0.3, [1.0, 1.5], [0.8, 1.1], [0.4, 0.5]),
            mode(0.7, [2.0, 2.6], [1.3, 1.6], [0.6, 0.8]),
        ],
    },
    Blueprint {
        name: "elephant",
        shape: Shape::Elephant,
        colors: [[0.5, 0.5, 0.52], [0.4, 0.4, 0.42], [0.9, 0.9, 0.85]],
        sizes: &[
            mode(0.3, [1.2, 2.0], [1.0, 1.5], [0.6, 0.9]),
            mode(0.7, [4.5, 6.5], [2.6, 3.5], [1.6, 2.2]),
        ],
    },
    Blueprint {
        name: "suitcase",
        shape: Shape::Suitcase,
        colors: [[0.1, 0.2, 0.4], [0.15, 0.15, 0.15], [0.6, 0.6, 0.6]],
        sizes: &[mode(1.0, [0.35, 0.5], [0.5, 0.8], [0.2, 0.3])],
    },
    Blueprint {
        name: "fire hydrant",
        shape: Shape::Hydrant,
        colors: [[0.8, 0.1, 0.1], [0.9, 0.8, 0.1], [0.7, 0.1, 0.1]],
        sizes: &[mode(1.0, [0.35, 0.45], [0.6, 0.9], [0.35, 0.45])],
    },
    Blueprint {
        name: "potted plant",
        shape: Shape::Bin,
        colors: [[0.6, 0.35, 0.2], [0.1, 0.5, 0.15], [0.15, 0.4, 0.1]],
        sizes: &[mode(1.0, [0.3, 0.6], [0.4, 1.2], [0.3, 0.6])],
    },
];

/// Draws a size `[length, height, width]` from the class's modes.
pub fn sample_size<R: Rng>(b: &Blueprint, rng: &mut R) -> [f64; 3] {
    let total: f64 = b.sizes.iter().map(|m| m.weight).sum();
    let mut pick = rng.gen_range(0.0..total);
    let mut chosen = b.sizes[0];
    for m in b.sizes {
        if pick < m.weight {
            chosen = *m;
            break;
        }
        pick -= m.weight;
    }
    let draw = |r: [f64; 2], rng: &mut R| {
        if r[1] > r[0] {
            rng.gen_range(r[0]..r[1])
        } else {
            r[0]
        }
    };
    let l = draw(chosen.length, rng);
    let h = draw(chosen.height, rng);
    let w = draw(chosen.width, rng);
    [l, h, w]
}

/// Parts in a unit frame: x in [-0.5, 0.5], y in [0, 1], z in [-0.5, 0.5]; scaled to the
/// object's size afterwards.
enum Part {
    Box {
        min: [f64; 3],
        max: [f64; 3],
        color: usize,
    },
    Ellipsoid {
        center: [f64; 3],
        radii: [f64; 3],
        color: usize,
    },
    /// A cylinder along axis 0 (x), 1 (y) or 2 (z).
    Cylinder {
        center: [f64; 3],
        radius: [f64; 2],
        half_length: f64,
        axis: usize,
        color: usize,
    },
}

fn b(min: [f64; 3], max: [f64; 3], color: usize) -> Part {
    Part::Box { min, max, color }
}

fn e(center: [f64; 3], radii: [f64; 3], color: usize) -> Part {
    Part::Ellipsoid {
        center,
        radii,
        color,
    }
}

fn cyl(center: [f64; 3], radius: [f64; 2], half_length: f64, axis: usize, color: usize) -> Part {
    Part::Cylinder {
        center,
        radius,
        half_length,
        axis,
        color,
    }
}

fn wheels(y: f64, r: f64, xs: &[f64]) -> Vec<Part> {
    let mut v = Vec::new();
    for &x in xs {
        for z in [-0.42, 0.42] {
            v.push(cyl([x, y, z], [r, r * 0.8], 0.08, 2, 2));
        }
    }
    v
}

fn parts(shape: Shape) -> Vec<Part> {
    match shape {
        Shape::Person => vec![
            b([-0.35, 0.0, -0.3], [-0.05, 0.47, 0.3], 1),
            b([0.05, 0.0, -0.3], [0.35, 0.47, 0.3], 1),
            b([-0.5, 0.47, -0.45], [0.5, 0.82, 0.45], 1),
            b([-0.5, 0.5, -0.3], [-0.4, 0.8, 0.3], 0),
            b([0.4, 0.5, -0.3], [0.5, 0.8, 0.3], 0),
            e([0.0, 0.91, 0.0], [0.25, 0.09, 0.4], 0),
        ],
        Shape::Car => {
            let mut p = vec![
                b([-0.5, 0.15, -0.5], [0.5, 0.55, 0.5], 0),
                b([-0.3, 0.55, -0.45], [0.25, 1.0, 0.45], 1),
            ];
            p.extend(wheels(0.16, 0.16, &[-0.32, 0.32]));
            p
        }
        Shape::Bus => {
            let mut p = vec![
                b([-0.5, 0.1, -0.5], [0.5, 0.62, 0.5], 0),
                b([-0.5, 0.62, -0.48], [0.5, 1.0, 0.48], 1),
            ];
            p.extend(wheels(0.1, 0.1, &[-0.35, 0.38]));
            p
        }
        Shape::Truck => {
            let mut p = vec![
                b([0.22, 0.12, -0.5], [0.5, 0.75, 0.5], 1),
                b([-0.5, 0.15, -0.5], [0.2, 1.0, 0.5], 0),
            ];
            p.extend(wheels(0.12, 0.12, &[-0.35, -0.15, 0.38]));
            p
        }
        Shape::Boat => vec![
            e([0.0, 0.25, 0.0], [0.5, 0.25, 0.5], 0),
            b([-0.45, 0.25, -0.45], [0.35, 0.4, 0.45], 0),
            b([-0.25, 0.4, -0.3], [0.15, 1.0, 0.3], 2),
        ],
        Shape::Bicycle => vec![
            cyl([-0.3, 0.3, 0.0], [0.3, 0.26], 0.05, 2, 1),
            cyl([0.3, 0.3, 0.0], [0.3, 0.26], 0.05, 2, 1),
            b([-0.3, 0.3, -0.05], [0.3, 0.36, 0.05], 0),
            b([-0.05, 0.3, -0.05], [0.02, 0.8, 0.05], 0),
            b([0.22, 0.3, -0.05], [0.28, 1.0, 0.05], 0),
            b([-0.12, 0.8, -0.5], [0.05, 0.85, 0.5], 2),
        ],
        Shape::Chair => vec![
            b([-0.5, 0.45, -0.5], [0.5, 0.52, 0.5], 0),
            b([-0.5, 0.0, -0.5], [-0.4, 0.45, -0.4], 1),
            b([0.4, 0.0, -0.5], [0.5, 0.45, -0.4], 1),
            b([-0.5, 0.0, 0.4], [-0.4, 0.45, 0.5], 1),
            b([0.4, 0.0, 0.4], [0.5, 0.45, 0.5], 1),
            b([-0.5, 0.52, 0.4], [0.5, 1.0, 0.5], 2),
        ],
        Shape::Couch => vec![
            b([-0.5, 0.05, -0.5], [0.5, 0.5, 0.5], 0),
            b([-0.5, 0.5, 0.2], [0.5, 1.0, 0.5], 1),
            b([-0.5, 0.5, -0.5], [-0.4, 0.75, 0.2], 1),
            b([0.4, 0.5, -0.5], [0.5, 0.75, 0.2], 1),
        ],
        Shape::Bed => vec![
            b([-0.5, 0.0, -0.5], [0.5, 0.35, 0.5], 1),
            b([-0.45, 0.35, -0.48], [0.5, 0.55, 0.48], 0),
            b([-0.5, 0.0, -0.5], [-0.44, 1.0, 0.5], 1),
            b([-0.4, 0.55, -0.4], [-0.25, 0.62, 0.4], 2),
        ],
        Shape::Table => vec![
            b([-0.5, 0.94, -0.5], [0.5, 1.0, 0.5], 0),
            b([-0.46, 0.0, -0.46], [-0.4, 0.94, -0.4], 1),
            b([0.4, 0.0, -0.46], [0.46, 0.94, -0.4], 1),
            b([-0.46, 0.0, 0.4], [-0.4, 0.94, 0.46], 1),
            b([0.4, 0.0, 0.4], [0.46, 0.94, 0.46], 1),
        ],
        Shape::Bench => vec![
            b([-0.5, 0.5, -0.5], [0.5, 0.56, 0.3], 0),
            b([-0.5, 0.56, 0.35], [0.5, 1.0, 0.5], 0),
            b([-0.45, 0.0, -0.45], [-0.38, 0.5, 0.45], 1),
            b([0.38, 0.0, -0.45], [0.45, 0.5, 0.45], 1),
        ],
        Shape::Tv => vec![
            b([-0.5, 0.2, 0.2], [0.5, 1.0, 0.5], 0),
            b([-0.47, 0.23, 0.18], [0.47, 0.97, 0.2], 1),
            b([-0.06, 0.0, -0.5], [0.06, 0.2, 0.5], 2),
        ],
        Shape::Laptop => vec![
            b([-0.5, 0.0, -0.5], [0.5, 0.08, 0.5], 0),
            b([-0.5, 0.08, 0.42], [0.5, 1.0, 0.5], 1),
        ],
        Shape::Refrigerator => vec![
            b([-0.5, 0.0, -0.5], [0.5, 1.0, 0.45], 0),
            b([-0.48, 0.62, 0.45], [0.48, 0.99, 0.5], 1),
            b([-0.48, 0.01, 0.45], [0.48, 0.6, 0.5], 1),
            b([0.3, 0.4, 0.5], [0.36, 0.55, 0.5], 2),
        ],
        Shape::Quadruped => vec![
            e([-0.05, 0.62, 0.0], [0.36, 0.2, 0.45], 0),
            cyl([-0.3, 0.25, -0.25], [0.09, 0.07], 0.25, 1, 1),
            cyl([-0.3, 0.25, 0.25], [0.09, 0.07], 0.25, 1, 1),
            cyl([0.2, 0.25, -0.25], [0.09, 0.07], 0.25, 1, 1),
            cyl([0.2, 0.25, 0.25], [0.09, 0.07], 0.25, 1, 1),
            e([0.38, 0.82, 0.0], [0.12, 0.18, 0.3], 0),
            e([0.42, 0.9, 0.0], [0.08, 0.1, 0.2], 2),
        ],
        Shape::Elephant => vec![
            e([-0.05, 0.62, 0.0], [0.38, 0.28, 0.48], 0),
            cyl([-0.28, 0.2, -0.28], [0.12, 0.1], 0.2, 1, 1),
            cyl([-0.28, 0.2, 0.28], [0.12, 0.1], 0.2, 1, 1),
            cyl([0.2, 0.2, -0.28], [0.12, 0.1], 0.2, 1, 1),
            cyl([0.2, 0.2, 0.28], [0.12, 0.1], 0.2, 1, 1),
            e([0.36, 0.78, 0.0], [0.12, 0.16, 0.3], 0),
            b([0.3, 0.55, -0.5], [0.36, 0.95, -0.32], 1),
            b([0.3, 0.55, 0.32], [0.36, 0.95, 0.5], 1),
            cyl([0.46, 0.45, 0.0], [0.04, 0.03], 0.25, 1, 0),
            b([0.42, 0.6, -0.12], [0.5, 0.64, -0.08], 2),
        ],
        Shape::Suitcase => vec![
            b([-0.5, 0.03, -0.5], [0.5, 0.88, 0.5], 0),
            b([-0.1, 0.88, -0.1], [0.1, 1.0, 0.1], 1),
            b([-0.45, 0.0, -0.45], [-0.35, 0.03, 0.45], 2),
            b([0.35, 0.0, -0.45], [0.45, 0.03, 0.45], 2),
        ],
        Shape::Hydrant => vec![
            cyl([0.0, 0.4, 0.0], [0.32, 0.32], 0.4, 1, 0),
            e([0.0, 0.82, 0.0], [0.34, 0.18, 0.34], 1),
            cyl([0.0, 0.55, 0.0], [0.12, 0.12], 0.5, 0, 2),
            cyl([0.0, 0.55, 0.0], [0.12, 0.12], 0.5, 2, 2),
            cyl([0.0, 0.03, 0.0], [0.45, 0.45], 0.03, 1, 0),
        ],
        Shape::Bin => vec![
            cyl([0.0, 0.2, 0.0], [0.4, 0.32], 0.2, 1, 0),
            e([0.0, 0.7, 0.0], [0.5, 0.3, 0.5], 1),
        ],
    }
}

fn push_quad(m: &mut TriangleMesh, q: [Point3<f64>; 4], color: [f32; 3]) {
    let base = m.positions.len() as u32;
    m.positions.extend_from_slice(&q);
    if let Some(c) = m.colors.as_mut() {
        c.extend([color; 4]);
    }
    m.triangles.push([base, base + 1, base + 2]);
    m.triangles.push([base, base + 2, base + 3]);
    m.triangle_materials.extend([0, 0]);
}

/// Colour with a deterministic stripe pattern, so that surfaces have texture to match.
fn textured(base: [f32; 3], p: &Point3<f64>) -> [f32; 3] {
    let s = ((p.x * 13.0).sin() * (p.y * 11.0).cos() + (p.z * 17.0).sin()) as f32;
    base.map(|c| (c * (0.85 + 0.12 * s)).clamp(0.0, 1.0))
}

fn add_part(m: &mut TriangleMesh, part: &Part, scale: &Vector3<f64>, colors: &[[f32; 3]; 3]) {
    let at = |u: [f64; 3]| Point3::new(u[0] * scale.x, u[1] * scale.y, u[2] * scale.z);
    match part {
        Part::Box { min, max, color } => {
            let c = |i: usize| {
                at([
                    if i & 1 == 0 { min[0] } else { max[0] },
                    if i & 2 == 0 { min[1] } else { max[1] },
                    if i & 4 == 0 { min[2] } else { max[2] },
                ])
            };
            // Outward-wound faces of the box with corners indexed by bits (x, y, z).
            for f in [
                [0, 2, 3, 1],
                [4, 5, 7, 6],
                [0, 1, 5, 4],
                [2, 6, 7, 3],
                [0, 4, 6, 2],
                [1, 3, 7, 5],
            ] {
                let q = f.map(c);
                let col = textured(colors[*color], &q[0]);
                push_quad(m, q, col);
            }
        }
        Part::Ellipsoid {
            center,
            radii,
            color,
        } => {
            let (stacks, slices) = (8, 12);
            let point = |i: usize, j: usize| {
                let th = std::f64::consts::PI * i as f64 / stacks as f64;
                let ph = std::f64::consts::TAU * j as f64 / slices as f64;
                at([
                    center[0] + radii[0] * th.sin() * ph.cos(),
                    center[1] + radii[1] * th.cos(),
                    center[2] + radii[2] * th.sin() * ph.sin(),
                ])
            };
            for i in 0..stacks {
                for j in 0..slices {
                    let q = [
                        point(i, j),
                        point(i, j + 1),
                        point(i + 1, j + 1),
                        point(i + 1, j),
                    ];
                    let col = textured(colors[*color], &q[0]);
                    push_quad(m, q, col);
                }
            }
        }
        Part::Cylinder {
            center,
            radius,
            half_length,
            axis,
            color,
        } => {
            let segments = 12;
            let point = |end: f64, k: usize| {
                let a = std::f64::consts::TAU * k as f64 / segments as f64;
                let (u, v) = (a.cos(), a.sin());
                let mut p = *center;
                let (i1, i2) = match axis {
                    0 => (1, 2),
                    1 => (2, 0),
                    _ => (0, 1),
                };
                p[*axis] += end * half_length;
                p[i1] += radius[0] * u;
                p[i2] += radius[1] * v;
                at(p)
            };
            let mid = |end: f64| {
                let mut p = *center;
                p[*axis] += end * half_length;
                at(p)
            };
            for k in 0..segments {
                let q = [
                    point(-1.0, k),
                    point(-1.0, k + 1),
                    point(1.0, k + 1),
                    point(1.0, k),
                ];
                let col = textured(colors[*color], &q[0]);
                push_quad(m, q, col);
                // Caps as degenerate quads (a triangle and a repeated point).
                push_quad(
                    m,
                    [
                        mid(1.0),
                        point(1.0, k),
                        point(1.0, k + 1),
                        point(1.0, k + 1),
                    ],
                    colors[*color],
                );
                push_quad(
                    m,
                    [
                        mid(-1.0),
                        point(-1.0, k + 1),
                        point(-1.0, k),
                        point(-1.0, k),
                    ],
                    colors[*color],
                );
            }
        }
    }
}

/// The class's mesh at size `[length, height, width]` (metres), in its own +Y-up frame.
pub fn build_mesh(b: &Blueprint, size: [f64; 3]) -> TriangleMesh {
    let scale = Vector3::new(size[0], size[1], size[2]);
    let mut m = TriangleMesh {
        colors: Some(Vec::new()),
        materials: vec![Material::default()],
        ..Default::default()
    };
    for part in parts(b.shape) {
        add_part(&mut m, &part, &scale, &b.colors);
    }
    m
}

pub fn blueprint(name: &str) -> Option<&'static Blueprint> {
    CATALOGUE.iter().find(|b| b.name == name)
}
