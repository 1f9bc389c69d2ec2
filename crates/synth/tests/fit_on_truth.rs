//! The review's fit to points (la3d-geometry's `fit_to_points`) on the synthetic world's
//! truth: from seeded boxes near each true box (IoU above 0.5), with the scene's points
//! (the clean depth map), its ground and the object's mask, the fit makes nearly every box
//! better and none much worse. The truth and the points come from the synthetic world;
//! only the fit is la3d's.
//!
//! Not yet the goal, which is that no fit lowers the IoU at all. A fit keeps the box's
//! rotation, so from a box turned off the truth moving a face can cost IoU: on the turned
//! set 17 of 510 fits lose, by at most 0.07. From boxes with the true rotation 2 of 549
//! lose (a horse and a boat, by at most 0.074).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use la3d_geometry::box_edit::{fit_to_points, EditError, FitContext};
use la3d_geometry::camera::point_map_from_depth;
use la3d_geometry::iou::iou_omni3d;
use la3d_geometry::plane::Plane;
use la3d_geometry::{Box3D, Point3, Rotation3, Vector3};
use la3d_synth::{coco3d_val_cameras, image_scene, Profile, SynthOptions};
use rand::{Rng, SeedableRng};

fn iou(a: &Box3D, b: &Box3D) -> f64 {
    iou_omni3d(&a.corners(), &b.corners())
}

/// The truth moved, resized and turned about its own up axis by up to `turn_rad`.
fn near(truth: &Box3D, turn_rad: f64, rng: &mut impl Rng) -> Option<Box3D> {
    let [w, h, l] = truth.dimensions_whl_m;
    let shift = Vector3::new(
        rng.gen_range(-0.15..0.15) * l,
        rng.gen_range(-0.15..0.15) * h,
        rng.gen_range(-0.15..0.15) * w,
    );
    let scale = |rng: &mut dyn rand::RngCore| rng.gen_range(0.75..1.35);
    let turn = Rotation3::from_axis_angle(&Vector3::y_axis(), rng.gen_range(-1.0..1.0) * turn_rad);
    Box3D::new(
        truth.center_in_cam + truth.cam_from_obj * shift,
        [w * scale(rng), h * scale(rng), l * scale(rng)],
        truth.cam_from_obj * turn,
    )
    .ok()
}

#[derive(Debug, Default)]
struct Tally {
    tried: u32,
    fitted: u32,
    refused: u32,
    better: u32,
    worse: u32,
    gain: f64,
    most_lost: f64,
}

/// Six seeded boxes near each visible object of 24 clean images, each fitted.
fn fit_near_the_truth(seed: u64, turn_rad: f64) -> Tally {
    println!("seed {seed}, turned up to {turn_rad} rad");
    let options = SynthOptions {
        images: 24,
        seed,
        profile: Profile::Clean,
        cameras: coco3d_val_cameras(),
        errors: None,
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut tally = Tally::default();
    for index in 0..options.images {
        let (scene, rendered, _) = image_scene(&options, index);
        let points: Vec<Point3<f64>> = point_map_from_depth(&scene.camera, &rendered.depth)
            .unwrap()
            .points_in_cam
            .into_iter()
            .flatten()
            .collect();
        // The world's ground is y = 0 (y down): in the camera's frame.
        let normal = scene.cam_from_world.rotation * Vector3::y();
        let ground = Plane {
            normal,
            offset_m: -normal.dot(&scene.cam_from_world.translation.vector),
        };
        for (k, object) in scene.objects.iter().enumerate() {
            let mask = &rendered.visible_masks[k];
            let Some(bounds) = mask.bounds().filter(|_| mask.area() >= 400) else {
                continue;
            };
            let mask_box = [
                f64::from(bounds.min_col),
                f64::from(bounds.min_row),
                f64::from(bounds.max_col) + 1.0,
                f64::from(bounds.max_row) + 1.0,
            ];
            let context = FitContext {
                ground: Some(ground),
                camera: Some(&scene.camera),
                mask_box_xyxy: Some(mask_box),
            };
            let truth = &object.box_in_cam;
            for _ in 0..6 {
                let Some(start) = near(truth, turn_rad, &mut rng) else {
                    continue;
                };
                let before = iou(&start, truth);
                if before <= 0.5 {
                    continue;
                }
                tally.tried += 1;
                match fit_to_points(&start, &points, &context) {
                    Ok(fit) => {
                        let after = iou(&fit, truth);
                        tally.fitted += 1;
                        tally.gain += after - before;
                        if after > before + 0.01 {
                            tally.better += 1;
                        }
                        if after < before - 1e-6 {
                            tally.worse += 1;
                            tally.most_lost = tally.most_lost.max(before - after);
                            println!(
                                "image {index} object {k} ({}): IoU {before:.3} -> {after:.3}",
                                object.blueprint.name
                            );
                        }
                    }
                    Err(EditError::FitRefused(_) | EditError::NoPoints) => tally.refused += 1,
                    Err(e) => panic!("image {index} object {k}: {e}"),
                }
            }
        }
    }
    println!(
        "{} boxes near the truth: {} fitted ({} better by over 0.01 IoU, {} worse by at most \
         {:.3}, mean gain {:.3}), {} refused",
        tally.tried,
        tally.fitted,
        tally.better,
        tally.worse,
        tally.most_lost,
        tally.gain / f64::from(tally.fitted.max(1)),
        tally.refused
    );
    assert!(tally.tried >= 100, "only {} trials", tally.tried);
    tally
}

/// Boxes moved and resized from the truth, turned up to 0.2 rad (11 degrees).
#[test]
fn a_fit_makes_nearly_every_box_near_the_truth_better_and_none_much_worse() {
    let t = fit_near_the_truth(41, 0.2);
    assert!(t.fitted * 10 > t.tried * 9, "{t:?}");
    assert!(t.better * 10 > t.fitted * 9, "the fit seldom helps: {t:?}");
    assert!(t.worse * 20 < t.fitted, "{t:?}");
    assert!(t.most_lost < 0.08, "{t:?}");
    assert!(t.gain / f64::from(t.fitted) > 0.1, "{t:?}");
}

/// With the true rotation a fit almost never loses.
#[test]
fn a_fit_from_the_true_rotation_almost_never_loses() {
    let t = fit_near_the_truth(41, 0.0);
    assert!(t.better * 20 > t.fitted * 19, "{t:?}");
    assert!(t.worse * 100 < t.fitted, "{t:?}");
    assert!(t.most_lost < 0.08, "{t:?}");
    assert!(t.gain / f64::from(t.fitted) > 0.15, "{t:?}");
}
