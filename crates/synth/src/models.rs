//! What the pipeline's models would return for a synthetic scene, corrupted the way real
//! models corrupt their outputs. The profile sets the size of every error.

use la3d_geometry::frames::{similarity, Similarity3};
use la3d_geometry::mesh::TriangleMesh;
use la3d_geometry::sampling::sample_surface;
use la3d_geometry::{DepthMap, PinholeCamera, Point2, Point3, Rotation3, Vector3};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::scene::SceneObject;
use crate::Profile;

/// Every error size of a profile (README: "Synthetic world").
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorModel {
    /// Relative depth: global scale log-uniform in [1/s, s].
    pub relative_scale_range: f64,
    /// Relative depth: per-pixel multiplicative noise (standard deviation).
    pub relative_noise: f64,
    /// Relative depth: amplitude of the smooth low-frequency warp.
    pub relative_warp: f64,
    /// Width in pixels of the band of mixed values along depth edges.
    pub edge_band_px: u32,
    /// Metric depth: global scale error, uniform in +-this.
    pub metric_scale_error: f64,
    /// Metric depth: per-pixel multiplicative noise (standard deviation).
    pub metric_noise: f64,
    /// Intrinsics given to the pipeline: focal length off by up to +-this (uniform).
    pub focal_error: f64,
    /// Mesh: heading unknown (uniform over 360 degrees) when true.
    pub unknown_heading: bool,
    /// Mesh: vertex noise, as a fraction of the object's size (standard deviation).
    pub vertex_noise: f64,
    /// Mesh: one axis stretched or squashed by up to this fraction.
    pub axis_stretch: f64,
    /// Elevation estimate noise, degrees (standard deviation).
    pub elevation_noise_deg: f64,
    /// 2D-3D matches per object, pixel noise (standard deviation) and outlier fraction.
    pub matches: usize,
    pub match_noise_px: f64,
    pub outlier_fraction: f64,
}

impl ErrorModel {
    pub fn of(profile: Profile) -> Self {
        let realistic = Self {
            relative_scale_range: 10.0,
            relative_noise: 0.01,
            relative_warp: 0.03,
            edge_band_px: 2,
            metric_scale_error: 0.15,
            metric_noise: 0.05,
            focal_error: 0.05,
            unknown_heading: true,
            vertex_noise: 0.01,
            axis_stretch: 0.10,
            elevation_noise_deg: 5.0,
            matches: 300,
            match_noise_px: 1.5,
            outlier_fraction: 0.3,
        };
        match profile {
            Profile::Clean => Self {
                relative_scale_range: 1.0,
                relative_noise: 0.0,
                relative_warp: 0.0,
                edge_band_px: 0,
                metric_scale_error: 0.0,
                metric_noise: 0.0,
                focal_error: 0.0,
                unknown_heading: false,
                vertex_noise: 0.0,
                axis_stretch: 0.0,
                elevation_noise_deg: 0.0,
                matches: 300,
                match_noise_px: 0.0,
                outlier_fraction: 0.0,
            },
            Profile::Realistic => realistic,
            Profile::Hard => Self {
                relative_scale_range: 100.0,
                relative_noise: 0.02,
                relative_warp: 0.06,
                edge_band_px: 4,
                metric_scale_error: 0.30,
                metric_noise: 0.10,
                focal_error: 0.10,
                vertex_noise: 0.02,
                axis_stretch: 0.20,
                elevation_noise_deg: 10.0,
                match_noise_px: 3.0,
                outlier_fraction: 0.5,
                ..realistic
            },
        }
    }
}

fn normal<R: Rng>(rng: &mut R) -> f64 {
    StandardNormal.sample(rng)
}

/// Per-image errors actually drawn (recorded in `synth_truth.json`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ImageErrors {
    pub relative_scale: f64,
    pub metric_scale: f64,
    pub focal_scale: f64,
}

/// Relative and metric depth maps and the intrinsics a model would report.
pub struct DepthOutputs {
    pub relative: Vec<f32>,
    pub metric: Vec<f32>,
    pub camera: PinholeCamera,
    pub errors: ImageErrors,
}

pub fn depth_outputs<R: Rng>(
    rng: &mut R,
    truth: &DepthMap,
    camera: &PinholeCamera,
    e: &ErrorModel,
) -> DepthOutputs {
    let (w, h) = (truth.width as usize, truth.height as usize);
    let relative_scale = if e.relative_scale_range > 1.0 {
        rng.gen_range(-e.relative_scale_range.ln()..e.relative_scale_range.ln())
            .exp()
    } else {
        1.0
    };
    let metric_scale = 1.0
        + if e.metric_scale_error > 0.0 {
            rng.gen_range(-e.metric_scale_error..e.metric_scale_error)
        } else {
            0.0
        };
    let focal_scale = 1.0
        + if e.focal_error > 0.0 {
            rng.gen_range(-e.focal_error..e.focal_error)
        } else {
            0.0
        };
    let (fx, fy) = (rng.gen_range(0.5..1.5), rng.gen_range(0.5..1.5));
    let (px, py) = (rng.gen_range(0.0..1.0), rng.gen_range(0.0..1.0));
    // Mixed values where depth jumps: the band around edges takes the mean of the extremes
    // in its neighbourhood, as a network blurs foreground into background.
    let mixed = mix_edges(truth, e.edge_band_px);
    let mut relative = Vec::with_capacity(w * h);
    let mut metric = Vec::with_capacity(w * h);
    for row in 0..h {
        for col in 0..w {
            let i = row * w + col;
            let z = f64::from(mixed[i]);
            if !DepthMap::is_valid_value(mixed[i]) {
                relative.push(f32::NAN);
                metric.push(f32::NAN);
                continue;
            }
            let warp = 1.0
                + e.relative_warp
                    * (std::f64::consts::TAU * (fx * col as f64 / w as f64 + px)).sin()
                    * (std::f64::consts::TAU * (fy * row as f64 / h as f64 + py)).cos();
            let r = z * relative_scale * warp * (1.0 + e.relative_noise * normal(rng));
            let m = z * metric_scale * (1.0 + e.metric_noise * normal(rng));
            relative.push(r.max(1e-6) as f32);
            metric.push(m.max(1e-6) as f32);
        }
    }
    let camera = PinholeCamera {
        fx: camera.fx * focal_scale,
        fy: camera.fy * focal_scale,
        ..*camera
    };
    DepthOutputs {
        relative,
        metric,
        camera,
        errors: ImageErrors {
            relative_scale,
            metric_scale,
            focal_scale,
        },
    }
}

fn mix_edges(truth: &DepthMap, band: u32) -> Vec<f32> {
    let (w, h) = (truth.width as usize, truth.height as usize);
    let v = &truth.values_m;
    if band == 0 {
        return v.clone();
    }
    let is_edge = |i: usize, j: usize| {
        let (a, b) = (v[i], v[j]);
        DepthMap::is_valid_value(a)
            && DepthMap::is_valid_value(b)
            && (a - b).abs() > 0.05 * a.min(b)
    };
    let mut edge = vec![false; w * h];
    for row in 0..h {
        for col in 0..w {
            let i = row * w + col;
            if (col + 1 < w && is_edge(i, i + 1)) || (row + 1 < h && is_edge(i, i + w)) {
                edge[i] = true;
            }
        }
    }
    let b = band as usize;
    let mut out = v.clone();
    for row in 0..h {
        for col in 0..w {
            if !edge[row * w + col] {
                continue;
            }
            let (r0, r1) = (row.saturating_sub(b), (row + b).min(h - 1));
            let (c0, c1) = (col.saturating_sub(b), (col + b).min(w - 1));
            let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
            for rr in r0..=r1 {
                for cc in c0..=c1 {
                    let z = v[rr * w + cc];
                    if DepthMap::is_valid_value(z) {
                        lo = lo.min(z);
                        hi = hi.max(z);
                    }
                }
            }
            let mid = (lo + hi) / 2.0;
            for rr in r0..=r1 {
                for cc in c0..=c1 {
                    if DepthMap::is_valid_value(out[rr * w + cc]) {
                        out[rr * w + cc] = mid;
                    }
                }
            }
        }
    }
    out
}

/// What the image-to-3D stage returns for one object, and the truth behind it.
pub struct ObjectOutputs {
    /// The mesh as a model returns it: +Y up, centred and normalised to a unit cube, under
    /// an unknown heading, with vertex noise and one axis stretched.
    pub mesh: TriangleMesh,
    /// `cam_from_mesh`: where the exported mesh's frame truly sits (exact up to the
    /// stretch and the vertex noise, which no similarity can undo).
    pub cam_from_mesh: Similarity3,
    /// The pose of the uncorrupted canonical frame, and the re-normalisation applied after
    /// the corruption (`mesh = (stretched canonical - center) / scale`).
    pub cam_from_canonical: Similarity3,
    pub renorm_center: Vector3<f64>,
    pub renorm_scale: f64,
    pub heading_deg: f64,
    pub stretch_axis: usize,
    pub stretch: f64,
    pub elevation_true_deg: f64,
    pub elevation_estimate_deg: f64,
    /// N x 5 rows: u, v (original-image pixels), X, Y, Z (canonical mesh frame).
    pub matches: Vec<[f64; 5]>,
    pub outliers: usize,
}

pub fn object_outputs<R: Rng>(
    rng: &mut R,
    object: &SceneObject,
    visible_pixels: &[usize],
    depth: &DepthMap,
    camera: &PinholeCamera,
    e: &ErrorModel,
    seed: u64,
) -> ObjectOutputs {
    let (lo, hi) = object.mesh.bounds().unwrap_or_default();
    let center = (lo.coords + hi.coords) / 2.0;
    let size = (hi - lo).max().max(f64::MIN_POSITIVE);
    let heading: f64 = if e.unknown_heading {
        rng.gen_range(0.0..360.0)
    } else {
        0.0
    };
    // canonical = R_heading * (obj - center) / size
    let canonical_from_obj = similarity(
        1.0 / size,
        Rotation3::from_axis_angle(&Vector3::y_axis(), heading.to_radians()),
        Vector3::zeros(),
    ) * similarity(1.0, Rotation3::identity(), -center);
    let cam_from_canonical =
        Similarity3::from_isometry(object.cam_from_obj, 1.0) * canonical_from_obj.inverse();
    let stretch_axis = rng.gen_range(0..3);
    let stretch = 1.0
        + if e.axis_stretch > 0.0 {
            rng.gen_range(-e.axis_stretch..e.axis_stretch)
        } else {
            0.0
        };
    let noisy = |p: Point3<f64>, rng: &mut R| {
        let mut q = p;
        q[stretch_axis] *= stretch;
        if e.vertex_noise > 0.0 {
            q += Vector3::new(normal(rng), normal(rng), normal(rng)) * e.vertex_noise;
        }
        q
    };
    let mut mesh = object.mesh.map_positions(|p| canonical_from_obj * p);
    for p in &mut mesh.positions {
        *p = noisy(*p, rng);
    }
    // Re-centre and renormalise after the corruption, as a model's export would be.
    let (renorm_center, renorm_scale) = match mesh.bounds() {
        Some((l, h)) => (
            (l.coords + h.coords) / 2.0,
            (h - l).max().max(f64::MIN_POSITIVE),
        ),
        None => (Vector3::zeros(), 1.0),
    };
    for p in &mut mesh.positions {
        *p = Point3::from((p.coords - renorm_center) / renorm_scale);
    }
    // The exported frame's pose (exact but for the stretch and the vertex noise).
    let cam_from_mesh =
        cam_from_canonical * similarity(renorm_scale, Rotation3::identity(), renorm_center);

    // Elevation of the camera above the object's horizontal plane, seen from the object.
    let obj_from_cam = object.cam_from_obj.inverse();
    let cam_in_obj = obj_from_cam * Point3::origin() - Point3::from(center);
    let elevation_true_deg = (cam_in_obj.y / cam_in_obj.norm()).asin().to_degrees();
    let elevation_estimate_deg = elevation_true_deg + e.elevation_noise_deg * normal(rng);

    // Matches: visible pixels lifted by the true depth into the (uncorrupted) canonical
    // frame, then the mesh's stretch, so that inliers agree with the mesh as exported up to
    // its re-normalisation; outliers pair random pixels near the object with random points
    // on the surface.
    let mut matches = Vec::with_capacity(e.matches);
    let n_out = (e.matches as f64 * e.outlier_fraction).round() as usize;
    let canonical_from_cam = cam_from_canonical.inverse();
    let w = depth.width as usize;
    let (mut u0, mut v0, mut u1, mut v1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for &i in visible_pixels {
        let (u, v) = ((i % w) as f64, (i / w) as f64);
        u0 = u0.min(u);
        v0 = v0.min(v);
        u1 = u1.max(u);
        v1 = v1.max(v);
    }
    let surface = sample_surface(&mesh, n_out.max(1), seed);
    if !visible_pixels.is_empty() {
        for k in 0..e.matches {
            if k < n_out {
                let s = surface[k % surface.len()].point;
                matches.push([
                    rng.gen_range(u0 - 20.0..u1 + 20.0),
                    rng.gen_range(v0 - 20.0..v1 + 20.0),
                    s.x,
                    s.y,
                    s.z,
                ]);
                continue;
            }
            let i = visible_pixels[rng.gen_range(0..visible_pixels.len())];
            let Some(z) = depth
                .values_m
                .get(i)
                .copied()
                .filter(|z| DepthMap::is_valid_value(*z))
            else {
                continue;
            };
            let (u, v) = ((i % w) as f64, (i / w) as f64);
            let p_cam = camera.unproject(&Point2::new(u, v), f64::from(z));
            let mut p = canonical_from_cam * p_cam;
            p[stretch_axis] *= stretch;
            let p = Point3::from((p.coords - renorm_center) / renorm_scale);
            matches.push([
                u + e.match_noise_px * normal(rng),
                v + e.match_noise_px * normal(rng),
                p.x,
                p.y,
                p.z,
            ]);
        }
    }
    ObjectOutputs {
        mesh,
        cam_from_mesh,
        cam_from_canonical,
        renorm_center,
        renorm_scale,
        heading_deg: heading,
        stretch_axis,
        stretch,
        elevation_true_deg,
        elevation_estimate_deg,
        matches,
        outliers: n_out.min(e.matches),
    }
}
