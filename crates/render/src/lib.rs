//! Pictures people can check: 3D boxes over the photo, a top-down view in metres, and the
//! scene's point map with the boxes as a PLY file. Pure: canvases and bytes in, canvases and
//! bytes out; the CLI and the coordinator read the images and write or serve the PNGs.

pub mod canvas;
pub mod overlay;

use canvas::{category_color, Canvas, Rgb};
use la3d_geometry::{PinholeCamera, Point3, Vector3};

/// A box to draw: corners in the camera frame (Omni3D order), and its label.
#[derive(Debug, Clone, PartialEq)]
pub struct DrawBox {
    pub corners: [Point3<f64>; 8],
    pub category_id: u64,
    pub label: String,
}

/// Box edges as corner pairs, and for each edge its two faces (indices into [`FACES`]).
const EDGES: [(usize, usize, usize, usize); 12] = [
    (0, 1, 0, 2),
    (1, 2, 0, 5),
    (2, 3, 0, 3),
    (3, 0, 0, 4),
    (4, 5, 1, 2),
    (5, 6, 1, 5),
    (6, 7, 1, 3),
    (7, 4, 1, 4),
    (0, 4, 2, 4),
    (1, 5, 2, 5),
    (2, 6, 3, 5),
    (3, 7, 3, 4),
];

/// Faces: -z, +z, -y, +y, -x, +x (local axes), as corner indices.
const FACES: [[usize; 4]; 6] = [
    [0, 1, 2, 3],
    [4, 5, 6, 7],
    [0, 1, 5, 4],
    [3, 2, 6, 7],
    [0, 3, 7, 4],
    [1, 2, 6, 5],
];

/// The face marked as the front: local +x, the box's heading.
const FRONT_FACE: usize = 5;

/// Whether a face is turned towards the camera at the origin.
fn faces_camera(c: &[Point3<f64>; 8], face: usize) -> bool {
    let center: Vector3<f64> = c.iter().map(|p| p.coords).sum::<Vector3<f64>>() / 8.0;
    let f = FACES[face];
    let fc: Vector3<f64> = f.iter().map(|&i| c[i].coords).sum::<Vector3<f64>>() / 4.0;
    let normal = fc - center;
    normal.dot(&fc) < 0.0
}

/// Clips a camera-frame segment to `z >= near` and projects it.
fn project_segment(
    cam: &PinholeCamera,
    a: Point3<f64>,
    b: Point3<f64>,
    near: f64,
) -> Option<((f64, f64), (f64, f64))> {
    if a.z < near && b.z < near {
        return None;
    }
    let clip = |p: Point3<f64>, q: Point3<f64>| {
        if p.z >= near {
            p
        } else {
            p + (q - p) * ((near - p.z) / (q.z - p.z))
        }
    };
    let (a, b) = (clip(a, b), clip(b, a));
    let (pa, pb) = (cam.project_unchecked(&a), cam.project_unchecked(&b));
    Some(((pa.x, pa.y), (pb.x, pb.y)))
}

/// Draws boxes over `canvas` (the photo): edges facing the camera solid, hidden edges
/// dashed and faint, the front face crossed, a label at the box's top-left.
pub fn draw_boxes(canvas: &mut Canvas, camera: &PinholeCamera, boxes: &[DrawBox]) {
    let near = 0.05;
    let width = (f64::from(canvas.width.max(canvas.height)) / 400.0).clamp(1.0, 4.0);
    for b in boxes {
        let color = category_color(b.category_id);
        let visible: Vec<bool> = (0..6).map(|f| faces_camera(&b.corners, f)).collect();
        for &(i, j, f1, f2) in &EDGES {
            let Some((pa, pb)) = project_segment(camera, b.corners[i], b.corners[j], near) else {
                continue;
            };
            if visible[f1] || visible[f2] {
                canvas.line(pa, pb, color, width, None, 1.0);
            } else {
                canvas.line(
                    pa,
                    pb,
                    color,
                    width * 0.7,
                    Some((3.0 * width, 3.0 * width)),
                    0.55,
                );
            }
        }
        let f = FACES[FRONT_FACE];
        for (i, j) in [(f[0], f[2]), (f[1], f[3])] {
            if let Some((pa, pb)) = project_segment(camera, b.corners[i], b.corners[j], near) {
                let alpha = if visible[FRONT_FACE] { 0.8 } else { 0.35 };
                canvas.line(pa, pb, color, width * 0.7, None, alpha);
            }
        }
        let pts: Vec<(f64, f64)> = b
            .corners
            .iter()
            .filter(|c| c.z >= near)
            .map(|c| {
                let p = camera.project_unchecked(c);
                (p.x, p.y)
            })
            .collect();
        if let (Some(x), Some(y)) = (
            pts.iter().map(|p| p.0).reduce(f64::min),
            pts.iter().map(|p| p.1).reduce(f64::min),
        ) {
            let scale = if canvas.width >= 800 { 2 } else { 1 };
            let tx = (x as i64).clamp(0, i64::from(canvas.width) - 8);
            let ty = (y as i64 - 10 * scale).clamp(0, i64::from(canvas.height) - 8);
            canvas.text(tx, ty, &b.label, color, scale);
        }
    }
}

/// Options of the top-down view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TopDown {
    pub size_px: u32,
}

impl Default for TopDown {
    fn default() -> Self {
        Self { size_px: 640 }
    }
}

/// A bird's-eye view (camera x to the right, depth z upwards, metres) with a 1 m grid, the
/// camera and its field of view, every box's footprint and heading; `gt` boxes drawn
/// dashed in white beside the labels.
pub fn top_down(
    camera: &PinholeCamera,
    labels: &[DrawBox],
    gt: &[DrawBox],
    options: &TopDown,
) -> Canvas {
    let n = options.size_px;
    let mut c = Canvas::new(n, n, [24, 24, 28]);
    let far = labels
        .iter()
        .chain(gt)
        .flat_map(|b| b.corners.iter().map(|p| p.z))
        .fold(8.0_f64, f64::max)
        + 2.0;
    let half_width = far * 0.55;
    let px_per_m = f64::from(n) / (2.0 * half_width).max(far);
    let to_px = |x: f64, z: f64| {
        (
            f64::from(n) / 2.0 + x * px_per_m,
            f64::from(n) - 10.0 - z * px_per_m,
        )
    };
    // Grid: every metre, stronger every 5 m.
    let steps = far.ceil() as i64 + 1;
    for k in -steps..=steps {
        let v = k as f64;
        let strong = k % 5 == 0;
        let (col, alpha) = if strong {
            ([120, 120, 130], 0.8)
        } else {
            ([70, 70, 80], 0.6)
        };
        c.line(to_px(v, 0.0), to_px(v, far), col, 1.0, None, alpha);
        if k >= 0 {
            c.line(
                to_px(-half_width, v),
                to_px(half_width, v),
                col,
                1.0,
                None,
                alpha,
            );
            if strong && k > 0 {
                let (x, y) = to_px(-half_width, v);
                c.text(
                    x as i64 + 4,
                    y as i64 - 10,
                    &format!("{k} m"),
                    [180, 180, 190],
                    1,
                );
            }
        }
    }
    // Camera and field of view.
    let left = -(camera.cx + 0.5) / camera.fx;
    let right = (f64::from(camera.width) - 0.5 - camera.cx) / camera.fx;
    let origin = to_px(0.0, 0.0);
    c.line(
        origin,
        to_px(left * far, far),
        [200, 200, 90],
        1.5,
        None,
        0.9,
    );
    c.line(
        origin,
        to_px(right * far, far),
        [200, 200, 90],
        1.5,
        None,
        0.9,
    );
    c.fill_rect(
        origin.0 as i64 - 5,
        origin.1 as i64 - 5,
        origin.0 as i64 + 5,
        origin.1 as i64 + 5,
        [255, 255, 120],
        1.0,
    );
    let mut draw = |b: &DrawBox, color: Rgb, dashed: bool| {
        // Footprint: the bottom face (local +y is down), and the heading: centre to front.
        let bottom = [3usize, 2, 6, 7];
        let dash = dashed.then_some((6.0, 4.0));
        for k in 0..4 {
            let (p, q) = (b.corners[bottom[k]], b.corners[bottom[(k + 1) % 4]]);
            c.line(to_px(p.x, p.z), to_px(q.x, q.z), color, 2.0, dash, 1.0);
        }
        let center: Vector3<f64> = b.corners.iter().map(|p| p.coords).sum::<Vector3<f64>>() / 8.0;
        let front: Vector3<f64> = FACES[FRONT_FACE]
            .iter()
            .map(|&i| b.corners[i].coords)
            .sum::<Vector3<f64>>()
            / 4.0;
        c.line(
            to_px(center.x, center.z),
            to_px(front.x, front.z),
            color,
            2.0,
            dash,
            1.0,
        );
    };
    for b in gt {
        draw(b, [255, 255, 255], true);
    }
    for b in labels {
        draw(b, category_color(b.category_id), false);
    }
    c
}

/// A binary PLY of the coloured point map (valid depth pixels unprojected with `camera`)
/// plus each box's 8 corners and 12 edges, coloured by category.
pub fn scene_ply(
    camera: &PinholeCamera,
    depth_m: &[f32],
    image: Option<&Canvas>,
    boxes: &[DrawBox],
) -> Vec<u8> {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut vertices: Vec<([f32; 3], Rgb)> = Vec::new();
    for row in 0..h {
        for col in 0..w {
            let Some(&z) = depth_m.get(row * w + col) else {
                continue;
            };
            if !(z.is_finite() && z > 0.0 && z < 9999.0) {
                continue;
            }
            let p = camera.unproject(
                &la3d_geometry::Point2::new(col as f64, row as f64),
                f64::from(z),
            );
            let color = image
                .and_then(|im| im.get(col as i64, row as i64))
                .unwrap_or([200, 200, 200]);
            vertices.push(([p.x as f32, p.y as f32, p.z as f32], color));
        }
    }
    let first_box_vertex = vertices.len();
    let mut edges: Vec<(u32, u32, Rgb)> = Vec::new();
    for (k, b) in boxes.iter().enumerate() {
        let color = category_color(b.category_id);
        for c in &b.corners {
            vertices.push(([c.x as f32, c.y as f32, c.z as f32], color));
        }
        let base = (first_box_vertex + 8 * k) as u32;
        for &(i, j, _, _) in &EDGES {
            edges.push((base + i as u32, base + j as u32, color));
        }
    }
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment la3d scene: point map and 3D boxes (metres, camera frame)\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nelement edge {}\nproperty int vertex1\nproperty int vertex2\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        vertices.len(),
        edges.len()
    );
    let mut out = header.into_bytes();
    out.reserve(vertices.len() * 15 + edges.len() * 11);
    for (p, c) in &vertices {
        for v in p {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(c);
    }
    for (a, b, c) in &edges {
        out.extend_from_slice(&(*a as i32).to_le_bytes());
        out.extend_from_slice(&(*b as i32).to_le_bytes());
        out.extend_from_slice(c);
    }
    out
}

/// A binary PLY of coloured points (metres, the camera frame): what three.js's PLYLoader
/// and the authors' 3d_annotator read as `depth_scene.ply`.
pub fn points_ply(positions: &[[f32; 3]], colours: &[[u8; 3]]) -> Vec<u8> {
    let n = positions.len().min(colours.len());
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment la3d scene points (metres, camera frame)\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    );
    let mut out = header.into_bytes();
    out.reserve(n * 15);
    for (p, c) in positions.iter().zip(colours) {
        for v in p {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(c);
    }
    out
}
