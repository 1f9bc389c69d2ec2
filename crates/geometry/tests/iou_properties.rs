//! Seeded property tests of the exact IoU, and agreement with Monte-Carlo estimates.

use la3d_geometry::frames::rigid;
use la3d_geometry::iou::{box3d_overlap, box_overlap};
use la3d_geometry::scenarios::{random_box, random_overlapping_box, random_rotation};
use la3d_geometry::{Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const SEED: u64 = 0x1a3d;

#[test]
fn self_iou_symmetry_bounds_and_rigid_invariance() {
    eprintln!("seed {SEED}");
    let mut rng = ChaCha8Rng::seed_from_u64(SEED);
    for i in 0..2000 {
        let a = random_box(&mut rng);
        let b = if i % 4 == 0 {
            random_box(&mut rng)
        } else {
            random_overlapping_box(&mut rng, &a)
        };
        let aa = box3d_overlap(&a.corners(), &a.corners()).unwrap();
        assert!(
            (aa.iou - 1.0).abs() < 1e-12,
            "pair {i}: self IoU {}",
            aa.iou
        );
        assert!((aa.volume_first - a.volume_m3()).abs() < 1e-12 * a.volume_m3());

        let ab = box_overlap(&a, &b);
        let ba = box_overlap(&b, &a);
        assert!((0.0..=1.0).contains(&ab.iou), "pair {i}: {}", ab.iou);
        assert!(
            (ab.iou - ba.iou).abs() < 1e-12,
            "pair {i}: {} vs {}",
            ab.iou,
            ba.iou
        );
        assert!(ab.intersection <= a.volume_m3().min(b.volume_m3()) + 1e-12);

        let motion = rigid(
            random_rotation(&mut rng),
            Vector3::new(
                rng.gen_range(-50.0..50.0),
                rng.gen_range(-50.0..50.0),
                rng.gen_range(-50.0..50.0),
            ),
        );
        let moved = box_overlap(&a.transformed(&motion), &b.transformed(&motion));
        assert!(
            (moved.iou - ab.iou).abs() < 1e-10,
            "pair {i}: {} vs {}",
            moved.iou,
            ab.iou
        );
    }
}

/// Monte-Carlo estimate of the intersection volume: uniform points in the bounding box of
/// `a`'s corners, counted when inside both boxes (point-in-box via each box's own frame).
#[test]
fn agrees_with_monte_carlo_within_three_standard_errors() {
    eprintln!("seed {SEED}");
    let mut rng = ChaCha8Rng::seed_from_u64(SEED + 1);
    let pairs = 600;
    let samples = 20_000;
    let mut within = 0;
    let mut z_sum = 0.0;
    for i in 0..pairs {
        let a = random_box(&mut rng);
        let b = random_overlapping_box(&mut rng, &a);
        let exact = box_overlap(&a, &b);
        let corners = a.corners();
        let (mut lo, mut hi) = (corners[0], corners[0]);
        for c in &corners {
            lo = lo.inf(c);
            hi = hi.sup(c);
        }
        let region = (hi - lo).product();
        let mut hits = 0usize;
        for _ in 0..samples {
            let p = Point3::new(
                rng.gen_range(lo.x..hi.x),
                rng.gen_range(lo.y..hi.y),
                rng.gen_range(lo.z..hi.z),
            );
            if a.contains(&p) && b.contains(&p) {
                hits += 1;
            }
        }
        let p_hat = hits as f64 / samples as f64;
        let estimate = p_hat * region;
        // Standard error from the exact fraction, so a pair with few hits is not overconfident.
        let p = exact.intersection / region;
        let se = region * (p * (1.0 - p) / samples as f64).sqrt();
        let z = (estimate - exact.intersection) / se.max(1e-300);
        z_sum += z;
        if z.abs() <= 3.0 {
            within += 1;
        } else {
            eprintln!(
                "pair {i}: exact {} MC {estimate} z {z:.2}",
                exact.intersection
            );
        }
    }
    let rate = within as f64 / pairs as f64;
    let mean_z = z_sum / pairs as f64;
    eprintln!("{within}/{pairs} within 3 SE, mean z {mean_z:.3}");
    // 99.73 % are expected within 3 SE; allow for chance, and catch any bias via mean z
    // (its own standard error is 1/sqrt(pairs) = 0.04).
    assert!(
        rate >= 0.99,
        "only {within}/{pairs} within 3 SE (seed {SEED})"
    );
    assert!(mean_z.abs() < 0.2, "biased: mean z {mean_z} (seed {SEED})");
}
