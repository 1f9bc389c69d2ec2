//! The rasteriser against analytic cases.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use la3d_geometry::frames::{rigid, similarity};
use la3d_geometry::iou::box_overlap;
use la3d_geometry::mesh::{box_mesh, Material, Texture, TriangleMesh};
use la3d_geometry::raster::{render, RenderOptions};
use la3d_geometry::scenarios::random_rotation;
use la3d_geometry::{Box3D, PinholeCamera, Point2, Point3, Rotation3, Similarity3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn camera(w: u32, h: u32, f: f64) -> PinholeCamera {
    PinholeCamera::new(
        f,
        f,
        (f64::from(w) - 1.0) / 2.0,
        (f64::from(h) - 1.0) / 2.0,
        w,
        h,
    )
    .unwrap()
}

fn quad(half: f64, z: f64) -> TriangleMesh {
    TriangleMesh {
        positions: vec![
            Point3::new(-half, -half, z),
            Point3::new(half, -half, z),
            Point3::new(half, half, z),
            Point3::new(-half, half, z),
        ],
        triangles: vec![[0, 1, 2], [0, 2, 3]],
        colors: None,
        uvs: Some(vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]),
        triangle_materials: vec![0, 0],
        materials: vec![Material::default()],
    }
}

#[test]
fn plane_seen_head_on_has_the_projected_area_and_exact_depth() {
    let cam = camera(512, 512, 500.0);
    // Sides of 300 px and more, so that one row or column of pixels is under 1 %.
    for (half, z) in [(0.5, 1.5), (0.2, 0.6), (1.0, 3.1)] {
        let r = render(
            &quad(half, z),
            &cam,
            &Similarity3::identity(),
            &RenderOptions::default(),
        );
        let expected = (cam.fx * 2.0 * half / z).powi(2);
        let got = r.covered_pixels() as f64;
        assert!((got / expected - 1.0).abs() < 0.01, "{got} vs {expected}");
        for (d, m) in r.depth.values_m.iter().zip(&r.mask) {
            if *m {
                assert!((f64::from(*d) - z).abs() < 1e-5 * z);
            } else {
                assert!(d.is_nan());
            }
        }
    }
}

/// Area of the convex hull of projected corners: the silhouette of a convex body.
fn hull_area(points: &[Point2<f64>]) -> f64 {
    let hull = la3d_geometry::boxfit::convex_hull(points);
    let mut a = 0.0;
    for i in 0..hull.len() {
        let (p, q) = (hull[i], hull[(i + 1) % hull.len()]);
        a += p.x * q.y - q.x * p.y;
    }
    a.abs() / 2.0
}

#[test]
fn boxes_cover_their_projected_silhouette() {
    let seed = 31;
    eprintln!("seed {seed}");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let cam = camera(640, 480, 600.0);
    for i in 0..50 {
        let b = Box3D::new(
            Point3::new(
                rng.gen_range(-0.5..0.5),
                rng.gen_range(-0.3..0.3),
                rng.gen_range(4.0..8.0),
            ),
            [
                rng.gen_range(0.5..1.5),
                rng.gen_range(0.5..1.5),
                rng.gen_range(0.5..1.5),
            ],
            random_rotation(&mut rng),
        )
        .unwrap();
        let mesh = box_mesh(b.half_extents_local());
        let pose = similarity(1.0, b.cam_from_obj, b.center_in_cam.coords);
        let r = render(
            &mesh,
            &cam,
            &pose,
            &RenderOptions {
                shade: false,
                ..Default::default()
            },
        );
        let projected: Vec<Point2<f64>> = b
            .corners()
            .iter()
            .map(|c| cam.project(c).unwrap())
            .collect();
        let expected = hull_area(&projected);
        let got = r.covered_pixels() as f64;
        assert!(
            (got / expected - 1.0).abs() < 0.01,
            "box {i}: {got} vs {expected}"
        );
        // The depth at the centre pixel is on the box surface, in front of the centre.
        let c = cam.project(&b.center_in_cam).unwrap();
        let (col, row) = (c.x.round() as u32, c.y.round() as u32);
        let z = f64::from(r.depth.get(col, row).unwrap());
        assert!(z < b.center_in_cam.z && z > b.center_in_cam.z - b.half_extents_local().norm());
        // Unprojecting the depth lands on the box (within a pixel's footprint).
        let p = la3d_geometry::raster::point_at(&r, &cam, col, row).unwrap();
        let grown = Box3D::new(
            b.center_in_cam,
            b.dimensions_whl_m.map(|d| d + 0.01),
            b.cam_from_obj,
        )
        .unwrap();
        assert!(grown.contains(&p));
    }
}

#[test]
fn near_plane_clipping_of_a_ground_plane_through_the_camera() {
    // A floor 1.5 m below the camera running from 5 m behind it to 50 m ahead.
    let h = 1.5;
    let floor = TriangleMesh {
        positions: vec![
            Point3::new(-50.0, h, -5.0),
            Point3::new(50.0, h, -5.0),
            Point3::new(50.0, h, 50.0),
            Point3::new(-50.0, h, 50.0),
        ],
        triangles: vec![[0, 1, 2], [0, 2, 3]],
        colors: None,
        uvs: None,
        triangle_materials: vec![0, 0],
        materials: vec![Material::default()],
    };
    let cam = camera(320, 240, 300.0);
    let r = render(
        &floor,
        &cam,
        &Similarity3::identity(),
        &RenderOptions::default(),
    );
    for row in 0..240u32 {
        let v = f64::from(row) - cam.cy;
        // Rows below the horizon see the floor at z = h fy / v, up to 50 m.
        let expected = if v > 0.0 { Some(h * cam.fy / v) } else { None };
        let got = r.depth.get(160, row).map(f64::from);
        match expected {
            Some(z) if z <= 49.0 => {
                let g = got.unwrap_or_else(|| panic!("row {row}: floor missing"));
                assert!((g - z).abs() < 1e-4 * z, "row {row}: {g} vs {z}");
            }
            Some(z) if z > 51.0 => assert!(got.is_none(), "row {row}"),
            None => assert!(got.is_none(), "row {row} above the horizon"),
            _ => {}
        }
    }
    // Everything behind the near plane was clipped away, so nothing is nearer than it.
    assert!(r
        .depth
        .values_m
        .iter()
        .filter(|d| !d.is_nan())
        .all(|d| *d >= 1e-3));
}

#[test]
fn texture_is_perspective_correct() {
    // A quad receding in depth, left half of the texture red and right half blue. The
    // colour boundary must sit where u = 0.5 projects, not halfway across the screen.
    let texture = Texture {
        width: 2,
        height: 1,
        rgba: vec![255, 0, 0, 255, 0, 0, 255, 255],
    };
    let mesh = TriangleMesh {
        positions: vec![
            Point3::new(-1.0, -0.5, 2.0),
            Point3::new(1.0, -0.5, 8.0),
            Point3::new(1.0, 0.5, 8.0),
            Point3::new(-1.0, 0.5, 2.0),
        ],
        triangles: vec![[0, 1, 2], [0, 2, 3]],
        colors: None,
        uvs: Some(vec![[0.0, 0.5], [1.0, 0.5], [1.0, 0.5], [0.0, 0.5]]),
        triangle_materials: vec![0, 0],
        materials: vec![Material {
            base_color: [1.0; 4],
            base_color_texture: Some(texture),
        }],
    };
    let cam = camera(400, 200, 200.0);
    let r = render(
        &mesh,
        &cam,
        &Similarity3::identity(),
        &RenderOptions::default(),
    );
    let rgb = r.rgb.unwrap();
    let row = 100usize;
    // 3D midpoint (0, 0, 5) projects to the centre column; the screen midpoint of the
    // quad's left (x = -100 + cx) and right (x = 25 + cx) edges is 37.5 px to the left.
    let boundary = (0..400)
        .filter(|&c| r.mask[row * 400 + c])
        .find(|&c| rgb[row * 400 + c][2] > rgb[row * 400 + c][0])
        .unwrap() as f64;
    assert!(
        (boundary - cam.cx).abs() <= 1.5,
        "boundary at {boundary}, expected {}",
        cam.cx
    );
}

#[test]
fn vertex_colours_are_interpolated_and_hidden_surfaces_removed() {
    let mut front = quad(0.5, 2.0);
    front.colors = Some(vec![[1.0, 0.0, 0.0]; 4]);
    let mut back = quad(1.5, 4.0);
    back.colors = Some(vec![[0.0, 1.0, 0.0]; 4]);
    let mut scene = back.clone();
    scene.append(front);
    let cam = camera(200, 200, 200.0);
    let r = render(
        &scene,
        &cam,
        &Similarity3::identity(),
        &RenderOptions::default(),
    );
    let rgb = r.rgb.unwrap();
    assert_eq!(rgb[100 * 200 + 100], [255, 0, 0]);
    assert_eq!(rgb[100 * 200 + 30], [0, 255, 0]);
    assert_eq!(rgb[0], [0, 0, 0]);
    assert!((f64::from(r.depth.get(100, 100).unwrap()) - 2.0).abs() < 1e-6);
}

#[test]
fn a_similarity_pose_scales_the_mesh() {
    // A unit cube scaled by 2 must render like a 2 m cube.
    let cam = camera(320, 240, 300.0);
    let unit = box_mesh(Vector3::new(0.5, 0.5, 0.5));
    let pose = similarity(2.0, Rotation3::identity(), Vector3::new(0.0, 0.0, 6.0));
    let a = render(&unit, &cam, &pose, &RenderOptions::default());
    let big = box_mesh(Vector3::new(1.0, 1.0, 1.0));
    let b = render(
        &big,
        &cam,
        &Similarity3::from_isometry(
            rigid(Rotation3::identity(), Vector3::new(0.0, 0.0, 6.0)),
            1.0,
        ),
        &RenderOptions::default(),
    );
    assert_eq!(a.mask, b.mask);
    let unit_box = Box3D::new(Point3::new(0.0, 0.0, 6.0), [2.0; 3], Rotation3::identity()).unwrap();
    assert!((box_overlap(&unit_box, &unit_box).iou - 1.0).abs() < 1e-12);
}
