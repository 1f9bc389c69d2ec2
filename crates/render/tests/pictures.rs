//! Pixel checks on boxes of known pose, a PLY read back by a real parser (ply-rs), and
//! golden images (regenerate with LA3D_UPDATE_GOLDEN=1).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use la3d_geometry::{Box3D, PinholeCamera, Point3, Rotation3, Vector3};
use la3d_render::canvas::{category_color, Canvas};
use la3d_render::{draw_boxes, scene_ply, top_down, DrawBox, TopDown};

fn camera() -> PinholeCamera {
    PinholeCamera::new(300.0, 300.0, 159.5, 119.5, 320, 240).unwrap()
}

fn cube_ahead() -> DrawBox {
    let b = Box3D::new(
        Point3::new(0.0, 0.0, 5.0),
        [1.0, 1.0, 1.0],
        Rotation3::identity(),
    )
    .unwrap();
    DrawBox {
        corners: b.corners(),
        category_id: 7,
        label: "person 0.90".into(),
    }
}

#[test]
fn a_box_of_known_pose_lands_where_its_projection_says() {
    let cam = camera();
    let mut c = Canvas::new(320, 240, [0, 0, 0]);
    let b = cube_ahead();
    draw_boxes(&mut c, &cam, std::slice::from_ref(&b));
    let color = category_color(7);
    let px = |p: &Point3<f64>| cam.project(p).unwrap();
    // The near face (z = 4.5) faces the camera: its edges are solid, in full colour.
    let mid = |i: usize, j: usize| {
        let (a, bb) = (px(&b.corners[i]), px(&b.corners[j]));
        ((a.x + bb.x) / 2.0, (a.y + bb.y) / 2.0)
    };
    let (x, y) = mid(1, 2);
    assert_eq!(c.get(x.round() as i64, y.round() as i64), Some(color));
    // The far face's edges are hidden: dashed (gaps) and faint (not full colour).
    let (a, e) = (px(&b.corners[5]), px(&b.corners[6]));
    let samples: Vec<_> = (0..=40)
        .map(|k| {
            let t = f64::from(k) / 40.0;
            c.get(
                (a.x + (e.x - a.x) * t).round() as i64,
                (a.y + (e.y - a.y) * t).round() as i64,
            )
            .unwrap()
        })
        .collect();
    let lit = samples.iter().filter(|p| **p != [0, 0, 0]).count();
    assert!(
        (8..=34).contains(&lit),
        "dashed edge lit at {lit}/41 samples"
    );
    assert!(
        samples.iter().all(|p| *p != color),
        "hidden edges must be fainter"
    );
    // Nothing far from the box.
    assert_eq!(c.get(5, 230), Some([0, 0, 0]));
    // The label sits above the box's top-left corner.
    let top_left = (px(&b.corners[0]).x as i64, px(&b.corners[0]).y as i64);
    let label_pixels = (top_left.0..top_left.0 + 60)
        .flat_map(|x| (top_left.1 - 12..top_left.1).map(move |y| (x, y)))
        .filter(|&(x, y)| c.get(x, y) == Some(color))
        .count();
    assert!(label_pixels > 10, "{label_pixels}");
}

#[test]
fn top_down_places_camera_grid_and_footprints_in_metres() {
    let cam = camera();
    let label = cube_ahead();
    let mut gt = cube_ahead();
    for p in &mut gt.corners {
        p.x += 2.0;
    }
    let c = top_down(
        &cam,
        std::slice::from_ref(&label),
        std::slice::from_ref(&gt),
        &TopDown { size_px: 400 },
    );
    // The camera marker is at the bottom centre.
    assert_eq!(c.get(200, 390), Some([255, 255, 120]));
    // The label's footprint edge at z = 4.5 m, x in [-0.5, 0.5], and the GT's 2 m right.
    let far = 8.0_f64.max(5.5) + 2.0;
    let px_per_m = 400.0 / (2.0 * far * 0.55_f64).max(far);
    let y = (400.0 - 10.0 - 4.5 * px_per_m).round() as i64;
    assert_eq!(c.get(200, y), Some(category_color(7)));
    let gx = (200.0 + 2.0 * px_per_m).round() as i64;
    assert!((-2..=2).any(|d| c.get(gx + d, y) == Some([255, 255, 255])));
}

#[test]
fn the_scene_ply_reads_back_with_a_real_parser() {
    use ply_rs::parser::Parser;
    use ply_rs::ply::{DefaultElement, Property};
    let cam = camera();
    let mut depth = vec![f32::NAN; 320 * 240];
    for v in depth.iter_mut().take(1000) {
        *v = 3.0;
    }
    let bytes = scene_ply(&cam, &depth, None, &[cube_ahead()]);
    let ply = Parser::<DefaultElement>::new()
        .read_ply(&mut std::io::Cursor::new(bytes))
        .unwrap();
    let vertices = &ply.payload["vertex"];
    assert_eq!(vertices.len(), 1000 + 8);
    assert_eq!(ply.payload["edge"].len(), 12);
    let z = |v: &DefaultElement| match v["z"] {
        Property::Float(f) => f,
        ref other => panic!("{other:?}"),
    };
    assert_eq!(z(&vertices[0]), 3.0);
    assert_eq!(z(&vertices[1000]), 4.5);
    match ply.payload["edge"][0]["vertex1"] {
        Property::Int(i) => assert_eq!(i, 1000),
        ref other => panic!("{other:?}"),
    }
}

#[test]
fn the_points_ply_reads_back_with_a_real_parser() {
    use ply_rs::parser::Parser;
    use ply_rs::ply::{DefaultElement, Property};
    let positions = [[0.5f32, -1.25, 3.0], [1e-3, 2.0, 40.0]];
    let colours = [[1u8, 2, 3], [250, 128, 0]];
    let bytes = la3d_render::points_ply(&positions, &colours);
    let ply = Parser::<DefaultElement>::new()
        .read_ply(&mut std::io::Cursor::new(bytes))
        .unwrap();
    let vertices = &ply.payload["vertex"];
    assert_eq!(vertices.len(), 2);
    for (v, (p, c)) in vertices.iter().zip(positions.iter().zip(colours)) {
        for (name, want) in ["x", "y", "z"].iter().zip(p) {
            assert_eq!(v[*name], Property::Float(*want));
        }
        for (name, want) in ["red", "green", "blue"].iter().zip(c) {
            assert_eq!(v[*name], Property::UChar(want));
        }
    }
}

fn golden_scene() -> (Canvas, Canvas) {
    let cam = camera();
    let pixels = (0..240u32)
        .flat_map(|y| (0..320u32).map(move |x| [(x * 255 / 320) as u8, (y * 255 / 240) as u8, 90]))
        .collect();
    let mut photo = Canvas::from_pixels(320, 240, pixels).unwrap();
    let tilted = Box3D::new(
        Point3::new(-0.8, 0.4, 6.0),
        [0.8, 1.2, 1.6],
        Rotation3::from_axis_angle(&Vector3::y_axis(), 0.6),
    )
    .unwrap();
    let boxes = vec![
        cube_ahead(),
        DrawBox {
            corners: tilted.corners(),
            category_id: 18,
            label: "chair 0.42".into(),
        },
    ];
    draw_boxes(&mut photo, &cam, &boxes);
    let top = top_down(&cam, &boxes, &boxes[..1], &TopDown { size_px: 256 });
    (photo, top)
}

fn compare_golden(name: &str, canvas: &Canvas) {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/golden")
        .join(name);
    let flat: Vec<u8> = canvas.pixels.iter().flatten().copied().collect();
    if std::env::var("LA3D_UPDATE_GOLDEN").is_ok() {
        image::RgbImage::from_raw(canvas.width, canvas.height, flat)
            .unwrap()
            .save(&path)
            .unwrap();
        return;
    }
    let golden = image::open(&path)
        .unwrap_or_else(|e| panic!("{}: {e} (LA3D_UPDATE_GOLDEN=1 makes it)", path.display()))
        .to_rgb8();
    assert_eq!(
        (golden.width(), golden.height()),
        (canvas.width, canvas.height)
    );
    let differing = golden
        .as_raw()
        .chunks_exact(3)
        .zip(flat.chunks_exact(3))
        .filter(|(a, b)| a.iter().zip(b.iter()).any(|(x, y)| x.abs_diff(*y) > 16))
        .count();
    let fraction = differing as f64 / f64::from(canvas.width * canvas.height);
    assert!(
        fraction < 0.005,
        "{name}: {differing} pixels differ from the golden image"
    );
}

#[test]
fn golden_images() {
    let (boxes, top) = golden_scene();
    compare_golden("boxes.png", &boxes);
    compare_golden("topdown.png", &top);
}
