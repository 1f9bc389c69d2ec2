//! PnP acceptance over 1,000 seeded trials per regime (see `scenarios::PnpRegime`).

use la3d_geometry::pnp::{solve_pnp_ransac, PnpRansacConfig};
use la3d_geometry::scenarios::{pnp_trial, pose_errors, PnpRegime};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn success_rate(regime: PnpRegime, trials: usize, seed: u64) -> f64 {
    let (max_rot_deg, max_trans_rel, _) = regime.acceptance();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut ok = 0;
    let mut worst = Vec::new();
    for t in 0..trials {
        let trial = pnp_trial(regime, &mut rng);
        let config = PnpRansacConfig {
            seed: seed ^ t as u64,
            ..Default::default()
        };
        match solve_pnp_ransac(&trial.points_in_obj, &trial.pixels, &trial.camera, &config) {
            Ok(sol) => {
                let (r, tr) = pose_errors(&sol.cam_from_obj, &trial.cam_from_obj);
                if r < max_rot_deg && tr < max_trans_rel {
                    ok += 1;
                } else {
                    worst.push((t, r, tr));
                }
            }
            Err(e) => {
                eprintln!("trial {t}: {e}");
                worst.push((t, f64::NAN, f64::NAN));
            }
        }
    }
    let rate = ok as f64 / trials as f64;
    eprintln!(
        "regime {} seed {seed}: {ok}/{trials} within {max_rot_deg} deg and {max_trans_rel}; failures (trial, deg, rel): {:?}",
        regime.name(),
        &worst[..worst.len().min(10)]
    );
    rate
}

#[test]
fn opencv_protocol_at_least_99_percent() {
    let seed = 20261213;
    let rate = success_rate(PnpRegime::OpenCv, 1000, seed);
    assert!(
        rate >= PnpRegime::OpenCv.acceptance().2,
        "rate {rate} (seed {seed})"
    );
}

#[test]
fn small_far_objects_at_least_95_percent() {
    let seed = 7;
    let rate = success_rate(PnpRegime::SmallFar, 1000, seed);
    assert!(
        rate >= PnpRegime::SmallFar.acceptance().2,
        "rate {rate} (seed {seed})"
    );
}
