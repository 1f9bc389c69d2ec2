//! Seeded synthetic scenarios with known answers, shared by the acceptance tests, the
//! benchmarks and `la3d bench`, so that all three measure the same thing.
//!
//! The truth here is drawn directly (poses, boxes, points); nothing is computed with the
//! solvers under test.

use nalgebra::{Point2, Point3, Rotation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::box3d::Box3D;
use crate::camera::PinholeCamera;
use crate::frames::{rigid, rotation_angle_between, Rigid3};
use crate::mesh::{Material, TriangleMesh};

/// A rotation drawn uniformly from SO(3) (normalised Gaussian quaternion).
pub fn random_rotation<R: Rng>(rng: &mut R) -> Rotation3<f64> {
    let q: [f64; 4] = std::array::from_fn(|_| StandardNormal.sample(rng));
    let q = nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]);
    UnitQuaternion::from_quaternion(q).to_rotation_matrix()
}

fn gaussian2<R: Rng>(rng: &mut R, sigma: f64) -> nalgebra::Vector2<f64> {
    let a: f64 = StandardNormal.sample(rng);
    let b: f64 = StandardNormal.sample(rng);
    nalgebra::Vector2::new(a, b) * sigma
}

/// The two PnP regimes of the acceptance tests.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PnpRegime {
    /// In the style of OpenCV's own solvePnPRansac tests: 500 points whose camera-frame z
    /// lies in [5, 10] and x, y in [-1, 1], a uniformly random object rotation, a 640x480
    /// camera with fx = fy = 600, 0.5 px Gaussian noise, 5 % outliers anywhere in the image.
    OpenCv,
    /// Small, far objects: 500 points on the surface of a 1 m cube at 5 to 40 m, somewhere
    /// in the field of view, fx = fy = 600, 1.5 px Gaussian noise, and 30 % outliers spread
    /// over the object's 2D box grown by 50 px on every side (wrong matches land near the
    /// object). At 40 m the cube spans 15 px, so this sits near the information limit:
    /// least squares on the true inliers, started at the true pose, meets the bar in 99.1 %
    /// of trials with 500 surface points, in 96.4 % with 300, and in 88.9 % with 300 points
    /// spread through the cube's volume.
    SmallFar,
}

impl PnpRegime {
    pub fn name(&self) -> &'static str {
        match self {
            PnpRegime::OpenCv => "opencv",
            PnpRegime::SmallFar => "small-far",
        }
    }

    /// (rotation error limit in degrees, relative translation error limit, required rate)
    pub fn acceptance(&self) -> (f64, f64, f64) {
        match self {
            PnpRegime::OpenCv => (0.1, 0.01, 0.99),
            PnpRegime::SmallFar => (2.0, 0.03, 0.95),
        }
    }
}

#[derive(Debug, Clone)]
pub struct PnpTrial {
    pub camera: PinholeCamera,
    pub points_in_obj: Vec<Point3<f64>>,
    pub pixels: Vec<Point2<f64>>,
    pub is_outlier: Vec<bool>,
    pub cam_from_obj: Rigid3,
}

/// One seeded trial of a regime.
pub fn pnp_trial<R: Rng>(regime: PnpRegime, rng: &mut R) -> PnpTrial {
    // Invariant: constant, valid intrinsics.
    let camera = PinholeCamera {
        fx: 600.0,
        fy: 600.0,
        cx: 319.5,
        cy: 239.5,
        width: 640,
        height: 480,
    };
    match regime {
        PnpRegime::OpenCv => {
            let cam_from_obj = rigid(
                random_rotation(rng),
                Vector3::new(
                    rng.gen_range(-0.5..0.5),
                    rng.gen_range(-0.5..0.5),
                    rng.gen_range(6.0..9.0),
                ),
            );
            let obj_from_cam = cam_from_obj.inverse();
            let n = 500;
            let mut points_in_obj = Vec::with_capacity(n);
            let mut pixels = Vec::with_capacity(n);
            let mut is_outlier = Vec::with_capacity(n);
            for i in 0..n {
                let p_cam = Point3::new(
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(5.0..10.0),
                );
                points_in_obj.push(obj_from_cam * p_cam);
                let outlier = i < n / 20;
                let px = if outlier {
                    Point2::new(rng.gen_range(0.0..640.0), rng.gen_range(0.0..480.0))
                } else {
                    camera.project_unchecked(&p_cam) + gaussian2(rng, 0.5)
                };
                pixels.push(px);
                is_outlier.push(outlier);
            }
            PnpTrial {
                camera,
                points_in_obj,
                pixels,
                is_outlier,
                cam_from_obj,
            }
        }
        PnpRegime::SmallFar => {
            let distance = rng.gen_range(5.0..40.0);
            // A direction inside the central 80 % of the field of view.
            let u = rng.gen_range(0.1..0.9) * 640.0;
            let v = rng.gen_range(0.1..0.9) * 480.0;
            let ray = camera.unproject(&Point2::new(u, v), 1.0).coords.normalize();
            let cam_from_obj = rigid(random_rotation(rng), ray * distance);
            let n = 500;
            // Matches lie on the object's surface: a random face of the cube, uniform on it.
            let points_in_obj: Vec<Point3<f64>> = (0..n)
                .map(|_| {
                    let mut p = [0.0; 3].map(|_: f64| rng.gen_range(-0.5..0.5));
                    p[rng.gen_range(0..3)] = if rng.gen_bool(0.5) { 0.5 } else { -0.5 };
                    Point3::new(p[0], p[1], p[2])
                })
                .collect();
            let clean: Vec<Point2<f64>> = points_in_obj
                .iter()
                .map(|p| camera.project_unchecked(&(cam_from_obj * p)))
                .collect();
            let (mut lo, mut hi) = (clean[0], clean[0]);
            for p in &clean {
                lo = lo.inf(p);
                hi = hi.sup(p);
            }
            let n_out = (n as f64 * 0.3).round() as usize;
            let mut pixels = Vec::with_capacity(n);
            let mut is_outlier = Vec::with_capacity(n);
            for (i, p) in clean.iter().enumerate() {
                let outlier = i < n_out;
                pixels.push(if outlier {
                    Point2::new(
                        rng.gen_range(lo.x - 50.0..hi.x + 50.0),
                        rng.gen_range(lo.y - 50.0..hi.y + 50.0),
                    )
                } else {
                    p + gaussian2(rng, 1.5)
                });
                is_outlier.push(outlier);
            }
            PnpTrial {
                camera,
                points_in_obj,
                pixels,
                is_outlier,
                cam_from_obj,
            }
        }
    }
}

/// (rotation error in degrees, translation error relative to the true distance).
pub fn pose_errors(estimate: &Rigid3, truth: &Rigid3) -> (f64, f64) {
    let rot = rotation_angle_between(&estimate.rotation, &truth.rotation).to_degrees();
    let trans = (estimate.translation.vector - truth.translation.vector).norm()
        / truth.translation.vector.norm();
    (rot, trans)
}

/// A random box: dimensions log-uniform in [0.2, 3] m, centre within a few metres, any
/// rotation.
pub fn random_box<R: Rng>(rng: &mut R) -> Box3D {
    let dims = [0; 3].map(|_| (rng.gen_range(0.2f64.ln()..3.0f64.ln())).exp());
    let center = Point3::new(
        rng.gen_range(-3.0..3.0),
        rng.gen_range(-2.0..2.0),
        rng.gen_range(4.0..12.0),
    );
    // Invariant: dimensions are positive and the centre finite by construction.
    Box3D {
        center_in_cam: center,
        dimensions_whl_m: dims,
        cam_from_obj: random_rotation(rng),
    }
}

/// A second box overlapping `a`: centred at a random point inside `a`, random size and
/// rotation. Overlap is guaranteed because the centre lies inside both boxes.
pub fn random_overlapping_box<R: Rng>(rng: &mut R, a: &Box3D) -> Box3D {
    let half = a.half_extents_local();
    let local = Vector3::new(
        rng.gen_range(-half.x..half.x),
        rng.gen_range(-half.y..half.y),
        rng.gen_range(-half.z..half.z),
    );
    let mut b = random_box(rng);
    b.center_in_cam = a.center_in_cam + a.cam_from_obj * local;
    b
}

/// A UV sphere with `2 * stacks * slices` triangles (minus the degenerate pole ones kept
/// for a predictable count), vertex-coloured by position.
pub fn uv_sphere(radius: f64, stacks: usize, slices: usize) -> TriangleMesh {
    let mut positions = Vec::new();
    let mut colors = Vec::new();
    for i in 0..=stacks {
        let theta = std::f64::consts::PI * i as f64 / stacks as f64;
        for j in 0..=slices {
            let phi = 2.0 * std::f64::consts::PI * j as f64 / slices as f64;
            let p = Vector3::new(
                theta.sin() * phi.cos(),
                theta.cos(),
                theta.sin() * phi.sin(),
            );
            positions.push(Point3::from(p * radius));
            colors.push([
                (p.x * 0.5 + 0.5) as f32,
                (p.y * 0.5 + 0.5) as f32,
                (p.z * 0.5 + 0.5) as f32,
            ]);
        }
    }
    let row = slices + 1;
    let mut triangles = Vec::with_capacity(2 * stacks * slices);
    for i in 0..stacks {
        for j in 0..slices {
            let a = (i * row + j) as u32;
            let b = (i * row + j + 1) as u32;
            let c = ((i + 1) * row + j) as u32;
            let d = ((i + 1) * row + j + 1) as u32;
            triangles.push([a, b, d]);
            triangles.push([a, d, c]);
        }
    }
    TriangleMesh {
        positions,
        triangle_materials: vec![0; triangles.len()],
        triangles,
        colors: Some(colors),
        uvs: None,
        materials: vec![Material::default()],
    }
}

/// Outliers of [`scale_fit_data`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScaleOutliers {
    /// Far from the line (background or sky seen through the object): y = s U(60, 120),
    /// beyond the reference's MAD-of-y threshold.
    Gross,
    /// Multiplicative, either way: y = s x f or s x / f with f in [1.5, 4]; the ones at
    /// small x fall inside the reference's MAD band.
    Multiplicative,
}

/// Depth-alignment-like data: x in [0.5, 20], y = s x (1 + 2 % Gaussian noise), and 40 %
/// of the points replaced by outliers of the given kind.
pub fn scale_fit_data<R: Rng>(
    rng: &mut R,
    n: usize,
    s: f64,
    outliers: ScaleOutliers,
) -> (Vec<f64>, Vec<f64>) {
    let mut x = Vec::with_capacity(n);
    let mut y = Vec::with_capacity(n);
    for i in 0..n {
        let xi = rng.gen_range(0.5..20.0);
        let yi = if i % 5 < 2 {
            match outliers {
                ScaleOutliers::Gross => s * rng.gen_range(60.0..120.0),
                ScaleOutliers::Multiplicative => {
                    let factor = rng.gen_range(1.5..4.0);
                    if rng.gen_bool(0.5) {
                        s * xi * factor
                    } else {
                        s * xi / factor
                    }
                }
            }
        } else {
            let noise: f64 = StandardNormal.sample(rng);
            s * xi * (1.0 + 0.02 * noise)
        };
        x.push(xi);
        y.push(yi);
    }
    (x, y)
}

/// Two boxes' corners, Omni3D order.
pub type CornerPair = ([Point3<f64>; 8], [Point3<f64>; 8]);

/// `n` pairs of overlapping random boxes as corner arrays (the IoU benchmark's load).
pub fn overlapping_corner_pairs<R: Rng>(rng: &mut R, n: usize) -> Vec<CornerPair> {
    (0..n)
        .map(|_| {
            let a = random_box(rng);
            let b = random_overlapping_box(rng, &a);
            (a.corners(), b.corners())
        })
        .collect()
}

/// The rasteriser benchmark's load: a 20,000-triangle vertex-coloured sphere of radius
/// 0.5 m filling most of a 512x512 view from 1.5 m.
pub fn raster_workload() -> (TriangleMesh, PinholeCamera, crate::frames::Similarity3) {
    let mesh = uv_sphere(0.5, 100, 100);
    // Invariant: constant, valid intrinsics.
    let camera = PinholeCamera {
        fx: 560.44,
        fy: 560.44,
        cx: 255.5,
        cy: 255.5,
        width: 512,
        height: 512,
    };
    let pose = crate::frames::similarity(
        1.0,
        Rotation3::from_euler_angles(0.3, 0.7, 0.0),
        Vector3::new(0.0, 0.0, 1.5),
    );
    (mesh, camera, pose)
}
