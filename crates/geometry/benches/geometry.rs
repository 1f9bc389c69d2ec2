//! Criterion benchmarks of the geometry core: `cargo bench -p la3d-geometry`.
//! `la3d bench` measures the same loads and prints a table against the targets.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use la3d_geometry::iou::{box3d_overlap, overlap_unchecked};
use la3d_geometry::pnp::{solve_pnp_ransac, PnpRansacConfig};
use la3d_geometry::ransac::{fit_scale_ransac, ScaleFitMethod, ScaleRansacConfig};
use la3d_geometry::raster::{render_into, Render, RenderOptions};
use la3d_geometry::scenarios::{
    overlapping_corner_pairs, pnp_trial, raster_workload, scale_fit_data, PnpRegime, ScaleOutliers,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn iou(c: &mut Criterion) {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let pairs = overlapping_corner_pairs(&mut rng, 1000);
    let mut g = c.benchmark_group("iou");
    g.throughput(Throughput::Elements(pairs.len() as u64));
    g.bench_function("overlapping_pairs_strict", |b| {
        b.iter(|| {
            for (x, y) in &pairs {
                black_box(box3d_overlap(black_box(x), black_box(y)).ok());
            }
        })
    });
    g.bench_function("overlapping_pairs_unchecked", |b| {
        b.iter(|| {
            for (x, y) in &pairs {
                black_box(overlap_unchecked(black_box(x), black_box(y)));
            }
        })
    });
    let far: Vec<_> = pairs
        .iter()
        .map(|(x, y)| {
            (
                *x,
                y.map(|p| p + la3d_geometry::Vector3::new(100.0, 0.0, 0.0)),
            )
        })
        .collect();
    g.bench_function("disjoint_pairs_early_exit", |b| {
        b.iter(|| {
            for (x, y) in &far {
                black_box(overlap_unchecked(black_box(x), black_box(y)));
            }
        })
    });
    g.finish();
}

fn pnp(c: &mut Criterion) {
    let mut g = c.benchmark_group("pnp");
    for regime in [PnpRegime::OpenCv, PnpRegime::SmallFar] {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let trials: Vec<_> = (0..20).map(|_| pnp_trial(regime, &mut rng)).collect();
        g.throughput(Throughput::Elements(trials.len() as u64));
        g.bench_function(regime.name(), |b| {
            b.iter(|| {
                for t in &trials {
                    black_box(
                        solve_pnp_ransac(
                            &t.points_in_obj,
                            &t.pixels,
                            &t.camera,
                            &PnpRansacConfig::default(),
                        )
                        .ok(),
                    );
                }
            })
        });
    }
    g.finish();
}

fn raster(c: &mut Criterion) {
    let (mesh, camera, pose) = raster_workload();
    let mut g = c.benchmark_group("raster");
    let mut out = Render::empty();
    g.bench_function("sphere_20k_tris_512_depth_mask", |b| {
        let o = RenderOptions {
            shade: false,
            ..Default::default()
        };
        b.iter(|| render_into(black_box(&mut out), &mesh, &camera, &pose, &o))
    });
    g.bench_function("sphere_20k_tris_512_shaded", |b| {
        b.iter(|| {
            render_into(
                black_box(&mut out),
                &mesh,
                &camera,
                &pose,
                &RenderOptions::default(),
            )
        })
    });
    g.finish();
}

fn scale_fit(c: &mut Criterion) {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (x, y) = scale_fit_data(&mut rng, 100_000, 2.0, ScaleOutliers::Multiplicative);
    let mut g = c.benchmark_group("scale_fit");
    g.sample_size(10);
    g.throughput(Throughput::Elements(x.len() as u64));
    for (name, method) in [
        ("reference_100k", ScaleFitMethod::Reference),
        (
            "one_point_100k",
            ScaleFitMethod::OnePoint {
                relative_threshold: 0.1,
            },
        ),
    ] {
        let config = ScaleRansacConfig {
            method,
            ..Default::default()
        };
        g.bench_function(name, |b| {
            b.iter(|| black_box(fit_scale_ransac(&x, &y, &config).ok()))
        });
    }
    g.finish();
}

criterion_group!(benches, iou, pnp, raster, scale_fit);
criterion_main!(benches);
