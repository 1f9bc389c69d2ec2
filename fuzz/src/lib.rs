//! What each fuzz target does with its input, as functions: the targets in
//! `fuzz_targets/` call them, and `tests/fuzz_regressions.rs` runs every kept input through
//! the same functions on the stable toolchain (it includes this file by path).

use la3d_models::remote::Answer;

/// COCO instances files: parsing, and each annotation's segmentation decoded at its
/// image's size, as submission does.
pub fn coco_instances(data: &[u8]) {
    let Ok(dataset) = la3d_formats::coco::parse_instances("fuzz.json", data) else {
        return;
    };
    for a in &dataset.annotations {
        let Some(image) = dataset.images.iter().find(|i| i.id == a.image_id) else {
            continue;
        };
        // What submission does with each annotation: the selection rules, on its runs.
        let _ = la3d_formats::selection::select(
            a,
            image,
            &la3d_formats::selection::SelectionRules::default(),
        );
    }
}

/// One segmentation (polygons, uncompressed or compressed RLE) decoded and rasterised at a
/// size from the input (its first four bytes), as the pipeline does; selection's measures
/// on its runs checked against the bitmap's.
pub fn segmentation(data: &[u8]) {
    let [h0, h1, w0, w1, rest @ ..] = data else {
        return;
    };
    // The image size comes from the input too, kept to what a mask may be.
    let height = u32::from(u16::from_le_bytes([*h0, *h1]) % 2048);
    let width = u32::from(u16::from_le_bytes([*w0, *w1]) % 2048);
    let Ok(text) = std::str::from_utf8(rest) else {
        return;
    };
    let json = la3d_formats::scenarios::one_annotation_instances(width, height, text);
    let Ok(dataset) = la3d_formats::coco::parse_instances("fuzz.json", json.as_bytes()) else {
        return;
    };
    for a in &dataset.annotations {
        if let Some(seg) = &a.segmentation {
            if let Ok(rle) = la3d_formats::mask::decode_segmentation(seg, height, width) {
                let mask = rle.to_mask();
                // Selection's measures on the runs are the bitmap's, on every input.
                assert_eq!(rle.bounds(), mask.bounds());
                assert_eq!(rle.area(), mask.area());
                assert_eq!(rle.border_band_count(10), mask.border_band_count(10));
                // The bitmap opening at x4 is slow on big masks: compared on small ones.
                if u64::from(rle.height) * u64::from(rle.width) <= 256 * 256 {
                    use la3d_formats::selection::{opened_area, opened_area_of_runs};
                    assert_eq!(opened_area_of_runs(&rle, 4, 7), opened_area(&mask, 4, 7));
                }
            }
        }
    }
}

/// `.npy` files (depth maps, matches).
pub fn npy(data: &[u8]) {
    let _ = la3d_formats::npy::read_npy(data);
}

/// GLB and glTF meshes (artifacts and image-to-3D answers), no external files.
pub fn gltf(data: &[u8]) {
    let _ = la3d_geometry::mesh::mesh_from_gltf(data, &la3d_geometry::mesh::no_external_resources);
}

/// OBJ meshes, with an MTL that is the input again.
pub fn obj(data: &[u8]) {
    let mtl = |_: &str| -> Result<Vec<u8>, la3d_geometry::mesh::ResolveError> { Ok(data.to_vec()) };
    let _ = la3d_geometry::mesh::mesh_from_obj(data, &mtl);
}

/// The artifacts' side JSON files: cam_params.json and <id>.elevation.json.
pub fn side_json(data: &[u8]) {
    let _ = la3d_pipeline::artifacts::parse_camera("cam_params.json", data);
    let _ = la3d_pipeline::artifacts::parse_elevation("1.elevation.json", data);
}

/// Omni3D-style box files, both forms.
pub fn box_file(data: &[u8]) {
    let _ = la3d_formats::boxes::parse_box_file("boxes.json", data, &|id| Ok(format!("{id}.jpg")));
}

/// COCO3D / Omni3D ground truth and prediction files (`la3d eval`'s inputs).
pub fn coco3d(data: &[u8]) {
    let _ = la3d_formats::coco3d::parse_coco3d("gt.json", data);
    let _ = la3d_formats::coco3d::parse_predictions("pred.json", data);
}

/// Open Inference Protocol answers of a model server, JSON or with the binary tensor
/// extension (the first byte says which, the next two the JSON header's length), every
/// output read each way a capability reads one.
pub fn oip_answer(data: &[u8]) {
    let [mode, a, b, rest @ ..] = data else {
        return;
    };
    let json_length = (mode & 1 == 1).then(|| usize::from(u16::from_le_bytes([*a, *b])));
    let Ok(answer) = Answer::decode("fuzz", rest, json_length, &[]) else {
        return;
    };
    let side = u32::from(mode >> 4) + 1;
    for name in answer.names() {
        let _ = answer.floats(name);
        let _ = answer.fp32(name);
        let _ = answer.inside(name);
        let _ = answer.bytes(name);
        let _ = answer.integers(name);
    }
    if answer.has("depth") {
        let _ = answer.depth(side, side);
    }
}

/// An annotator's change to an image under review (`POST .../review/images/{image}/changes`),
/// and a box it carries bounded (`within_limits`), checked and edited the ways the page edits one: the first byte
/// picks the edit, the next eight give its amount.
pub fn review_change(data: &[u8]) {
    use la3d_geometry::box_edit::{apply, fit_to_points, Anchor, BoxEdit, LocalAxis};
    let [pick, amount @ ..] = data else {
        return;
    };
    let Ok(body) = serde_json::from_slice::<la3d_api::ReviewChangeBody>(amount) else {
        return;
    };
    let (la3d_api::ReviewChange::Edit { new_box, .. }
    | la3d_api::ReviewChange::Add { new_box, .. }) = body.change
    else {
        return;
    };
    // The coordinator's bound on a person's box comes first (a box beyond it is refused).
    let _ = new_box.within_limits();
    let Ok(b) = la3d_geometry::Box3D::from_omni3d(
        new_box.center_cam,
        new_box.dimensions,
        new_box.r_cam,
        1e-6,
    ) else {
        return;
    };
    let by = new_box.center_cam[0];
    let axis = [LocalAxis::X, LocalAxis::Y, LocalAxis::Z][usize::from(*pick % 3)];
    let edit = match pick / 3 % 7 {
        0 => BoxEdit::Nudge { axis, by_m: by },
        1 => BoxEdit::Resize {
            axis,
            by_m: by,
            anchor: Anchor::NegativeFace,
        },
        2 => BoxEdit::Rotate {
            axis_in_cam: la3d_geometry::Vector3::new(by, 1.0, new_box.center_cam[1]),
            angle_rad: new_box.center_cam[2],
        },
        3 => BoxEdit::FlipHeading,
        4 => BoxEdit::DragCorner {
            corner: usize::from(*pick % 9),
            to_in_cam: la3d_geometry::Point3::new(by, new_box.dimensions[0], 5.0),
        },
        5 => BoxEdit::Translate {
            by_in_cam: la3d_geometry::Vector3::new(by, by, by),
        },
        _ => {
            // With a ground through the box and a camera, so every guard runs.
            let camera = la3d_geometry::PinholeCamera::new(500.0, 500.0, 320.0, 240.0, 640, 480);
            let context = la3d_geometry::box_edit::FitContext {
                ground: Some(la3d_geometry::plane::Plane {
                    normal: la3d_geometry::Vector3::new(0.0, 1.0, 0.0),
                    offset_m: -b.center_in_cam.y,
                }),
                camera: camera.as_ref().ok(),
                mask_box_xyxy: Some([0.0, 0.0, by.abs().min(640.0), 480.0]),
            };
            let _ = fit_to_points(&b, &b.corners(), &context);
            return;
        }
    };
    let _ = apply(&b, &edit);
}

/// A point cloud as the coordinator sends the review page one (`GET .../points`): decoded,
/// and what decodes encodes back to the same bytes.
pub fn point_cloud(data: &[u8]) {
    if let Ok(cloud) = la3d_api::PointCloud::from_bytes(data) {
        let again = cloud.to_bytes();
        assert!(
            again.as_deref() == Ok(data),
            "a decoded cloud encodes to other bytes"
        );
    }
}

/// The authors' refinement tool's output (`3dbox_refined.json`, `annotation_meta.json`),
/// as `la3d review annotator-import` reads it: every box rebuilt from its corners must have
/// positive finite sizes and a rotation.
pub fn annotator_refined(data: &[u8]) {
    use la3d_formats::annotator::{parse_meta, parse_refined};
    if let Ok(boxes) = parse_refined("3dbox_refined.json", data) {
        for b in boxes {
            let d = b.refined.dimensions_whl_m;
            assert!(d.iter().all(|v| v.is_finite() && *v > 0.0), "{d:?}");
            let m = b.refined.cam_from_obj.matrix();
            assert!((m.determinant() - 1.0).abs() < 1e-6, "not a rotation: {m}");
        }
    }
    let _ = parse_meta("annotation_meta.json", data);
}

/// What a target does with one input.
pub type Target = fn(&[u8]);

/// Every target by the name `cargo fuzz` knows it by.
/// Object-store URLs a submission names (`coco`, `images`, ...), and a COCO `file_name`
/// under a bucket's folder: a URL in normal form parses to itself and lies under itself;
/// a name joined under a folder stays under it.
pub fn object_url(data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    let (url, name) = text.split_once('\n').unwrap_or((&text, "x"));
    let Ok(parsed) = la3d_data::ObjectUrl::parse(url) else {
        return;
    };
    let normal = parsed.normal();
    let again = la3d_data::ObjectUrl::parse(&normal).expect("a normal URL parses");
    assert_eq!(again, parsed, "{url:?}");
    assert!(parsed.is_under(&again));
    let folder = std::path::PathBuf::from(&normal);
    if let Ok(joined) = la3d_pipeline::artifacts::file_under(&folder, name) {
        let joined = joined.to_string_lossy().to_string();
        let inside = la3d_data::ObjectUrl::parse(&joined).expect("a joined URL parses");
        assert!(inside.is_under(&parsed), "{joined:?} left {normal:?}");
    }
}

/// A models file's text: parsed or refused, never a panic, and a refusal that names a
/// place (the error placement walks the document's spans).
pub fn models_config(data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    if let Err(e) = la3d_models::ModelsConfig::parse(&text) {
        assert!(!e.to_string().is_empty());
    }
}

pub const TARGETS: [(&str, Target); 14] = [
    ("coco_instances", coco_instances),
    ("segmentation", segmentation),
    ("npy", npy),
    ("gltf", gltf),
    ("obj", obj),
    ("side_json", side_json),
    ("box_file", box_file),
    ("coco3d", coco3d),
    ("oip_answer", oip_answer),
    ("review_change", review_change),
    ("point_cloud", point_cloud),
    ("annotator_refined", annotator_refined),
    ("object_url", object_url),
    ("models_config", models_config),
];
