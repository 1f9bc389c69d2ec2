//! Seeded, area-weighted sampling of points on a mesh surface.

use nalgebra::Point3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::mesh::TriangleMesh;

/// A point on the surface, with the triangle it lies on and its barycentric coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfaceSample {
    pub point: Point3<f64>,
    pub triangle: usize,
    pub barycentric: [f64; 3],
}

/// `count` points distributed uniformly over the surface area (triangles chosen with
/// probability proportional to area, then a uniform point in the triangle). Returns an
/// empty list for a mesh without area.
pub fn sample_surface(mesh: &TriangleMesh, count: usize, seed: u64) -> Vec<SurfaceSample> {
    let mut cumulative = Vec::with_capacity(mesh.triangles.len());
    let mut total = 0.0;
    for t in 0..mesh.triangles.len() {
        total += mesh.triangle_area(t);
        cumulative.push(total);
    }
    if total.is_nan() || total <= 0.0 {
        return Vec::new();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..count)
        .map(|_| {
            let target = rng.gen::<f64>() * total;
            let t = cumulative
                .partition_point(|&c| c <= target)
                .min(cumulative.len() - 1);
            // sqrt warp: uniform density over the triangle.
            let r1 = rng.gen::<f64>().sqrt();
            let r2 = rng.gen::<f64>();
            let barycentric = [1.0 - r1, r1 * (1.0 - r2), r1 * r2];
            let [a, b, c] = mesh.triangles[t].map(|i| mesh.positions[i as usize].coords);
            let point = Point3::from(a * barycentric[0] + b * barycentric[1] + c * barycentric[2]);
            SurfaceSample {
                point,
                triangle: t,
                barycentric,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::box_mesh;
    use nalgebra::Vector3;

    #[test]
    fn samples_follow_face_areas() {
        // Faces with normals along x have area 4*6 = 24 each, along y 2*6 = 12, along z 2*4 = 8.
        let mesh = box_mesh(Vector3::new(1.0, 2.0, 3.0));
        let n = 40_000;
        let samples = sample_surface(&mesh, n, 7);
        let on_x = samples
            .iter()
            .filter(|s| (s.point.x.abs() - 1.0).abs() < 1e-9)
            .count();
        let p = 48.0 / 88.0;
        let expected = p * n as f64;
        let se = (n as f64 * p * (1.0 - p)).sqrt();
        assert!(
            (on_x as f64 - expected).abs() < 4.0 * se,
            "{on_x} vs {expected}"
        );
        assert!(samples.iter().all(|s| s.point.x.abs() <= 1.0 + 1e-12
            && s.point.y.abs() <= 2.0 + 1e-12
            && s.point.z.abs() <= 3.0 + 1e-12));
    }

    #[test]
    fn same_seed_same_samples() {
        let mesh = box_mesh(Vector3::new(1.0, 1.0, 1.0));
        assert_eq!(sample_surface(&mesh, 100, 3), sample_surface(&mesh, 100, 3));
        assert_ne!(sample_surface(&mesh, 100, 3), sample_surface(&mesh, 100, 4));
    }
}
