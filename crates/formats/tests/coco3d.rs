//! COCO3D writing and reading: field consistency, the category table, and real files.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use la3d_formats::categories::{self, CATEGORIES};
use la3d_formats::coco3d::{
    annotation_from_box, parse_coco3d, parse_predictions, projected_bbox, read_box, Annotation,
    AnnotationSource, Image, Predictions,
};
use la3d_geometry::{Box3D, PinholeCamera, Point3, Rotation3};

fn shared(name: &str) -> serde_json::Value {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../testdata")
        .join(name);
    serde_json::from_str(
        &std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display())),
    )
    .unwrap()
}

#[test]
fn the_embedded_category_table_matches_the_reference() {
    let table = shared("coco3d_categories.json");
    let reference = table["categories"].as_array().unwrap();
    assert_eq!(reference.len(), 80);
    for (ours, theirs) in CATEGORIES.iter().zip(reference) {
        assert_eq!(u64::from(ours.omni3d_id), theirs["id"].as_u64().unwrap());
        assert_eq!(ours.name, theirs["name"].as_str().unwrap());
        assert_eq!(
            ours.supercategory,
            theirs["supercategory"].as_str().unwrap()
        );
    }
    assert_eq!(
        u64::from(categories::COCO3D_DATASET_ID_VAL),
        table["dataset_id"]["val"].as_u64().unwrap()
    );
    assert_eq!(
        categories::COCO3D_IMAGE_ID_START_TRAIN,
        table["image_id_start"]["train"].as_u64().unwrap()
    );
    assert_eq!(categories::by_name("person").unwrap().omni3d_id, 7);
    assert_eq!(categories::by_name("airplane").unwrap().omni3d_id, 98);
    assert_eq!(
        CATEGORIES
            .iter()
            .filter(|c| categories::in_coco3d_eval(c.name))
            .count(),
        70
    );
}

fn image() -> Image {
    Image {
        id: 1_000_000,
        dataset_id: 22,
        width: 640,
        height: 480,
        file_path: "val2017/000000044260.jpg".into(),
        k: [[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]],
        src_90_rotate: 0,
        src_flagged: false,
        coco_image_id: Some(44260),
    }
}

fn tilted_box() -> Box3D {
    Box3D::new(
        Point3::new(0.4, 0.9, 6.0),
        [0.8, 1.6, 2.2],
        Rotation3::from_euler_angles(0.2, 0.9, -0.1),
    )
    .unwrap()
}

fn written() -> Annotation {
    let img = image();
    let src = AnnotationSource {
        id: 100_000_000,
        image: &img,
        category: categories::by_name("dog").unwrap(),
        coco_bbox_xywh: Some([100.0, 120.0, 80.0, 60.0]),
        coco_annotation_id: Some(5551),
        score: Some(0.75),
        diagnostics: None,
    };
    annotation_from_box(&src, &tilted_box()).unwrap()
}

#[test]
fn written_fields_all_come_from_one_box() {
    let a = written();
    let b = tilted_box();
    let r = la3d_formats::coco3d::rotation_of(&a).unwrap();
    let c = a.center_cam.unwrap();
    let [w, h, l] = a.dimensions.unwrap();
    let signs = [
        [-1., -1., -1.],
        [1., -1., -1.],
        [1., 1., -1.],
        [-1., 1., -1.],
        [-1., -1., 1.],
        [1., -1., 1.],
        [1., 1., 1.],
        [-1., 1., 1.],
    ];
    for (k, s) in signs.iter().enumerate() {
        let local = la3d_geometry::Vector3::new(s[0] * l / 2.0, s[1] * h / 2.0, s[2] * w / 2.0);
        let p = r * local + la3d_geometry::Vector3::new(c[0], c[1], c[2]);
        let q = a.bbox3D_cam[k];
        assert!(
            (p - la3d_geometry::Vector3::new(q[0], q[1], q[2])).norm() < 1e-9,
            "corner {k}"
        );
    }
    assert!((r.matrix().determinant() - 1.0).abs() < 1e-12);
    let cam = PinholeCamera::from_k(image().k, 640, 480).unwrap();
    assert_eq!(Some(a.bbox2D_proj), projected_bbox(&cam, &b.corners()));
    assert_eq!(a.bbox2D_tight, [100.0, 120.0, 180.0, 180.0]);
    assert_eq!((a.category_id, a.category_name.as_str()), (108, "dog"));
    assert_eq!(a.coco_annotation_id, Some(5551));
    assert!(!a.behind_camera);
    // The box projects inside the image, so clipping changes nothing.
    assert!(a.bbox2D_proj[0] > 0.0 && a.bbox2D_proj[2] < 640.0 && a.bbox2D_proj[3] < 480.0);
    assert_eq!(a.bbox2D_trunc, a.bbox2D_proj);
}

#[test]
fn written_files_read_back_without_disagreement() {
    let a = written();
    let file = serde_json::json!({
        "info": {"id": 22, "source": "COCO", "name": "COCO3D la3d", "split": "val", "version": "0.1", "url": ""},
        "images": [image()],
        "categories": [{"id": 108, "name": "dog", "supercategory": "animal"}],
        "annotations": [a],
    });
    let text = serde_json::to_string(&file).unwrap();
    assert!(text.contains("\"K\"") && text.contains("\"R_cam\"") && text.contains("\"valid3D\""));
    let back = parse_coco3d("labels.json", text.as_bytes()).unwrap();
    assert_eq!(back.annotations[0], a);
    let mut disagreements = Vec::new();
    let ann = &back.annotations[0];
    let read = read_box(
        ann.id,
        &ann.bbox3D_cam,
        ann.center_cam,
        ann.dimensions,
        ann.R_cam,
        &mut disagreements,
    );
    assert!(disagreements.is_empty(), "{disagreements:?}");
    let derived = read.derived.unwrap();
    assert!((derived.center_in_cam - tilted_box().center_in_cam).norm() < 1e-12);
}

#[test]
fn a_transposed_rotation_is_reported() {
    let mut a = written();
    let r = a.R_cam.unwrap();
    a.R_cam = Some([0, 1, 2].map(|i| [r[0][i], r[1][i], r[2][i]]));
    let mut d = Vec::new();
    read_box(
        a.id,
        &a.bbox3D_cam,
        a.center_cam,
        a.dimensions,
        a.R_cam,
        &mut d,
    );
    assert_eq!(d.len(), 1);
    assert_eq!(d[0].field, "R_cam");
    assert!(d[0].difference > 10.0);
}

#[test]
fn a_real_omni3d_annotation_is_read_consistently() {
    let cases = shared("cuboid_conversion_cases.json");
    let sink = cases["cases"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == "omni3d_sink_annotation")
        .unwrap();
    let a: Annotation = serde_json::from_value(sink["annotation"].clone()).unwrap();
    let mut d = Vec::new();
    let read = read_box(
        a.id,
        &a.bbox3D_cam,
        a.center_cam,
        a.dimensions,
        a.R_cam,
        &mut d,
    );
    assert!(d.is_empty(), "{d:?}");
    assert!(read.derived.is_some());
    assert_eq!(a.category_name, "sink");
}

#[test]
fn predictions_in_both_forms() {
    let a = written();
    let list = serde_json::json!([{
        "image_id": 1_000_000, "category_id": 108, "bbox": [10.0, 20.0, 30.0, 40.0], "score": 0.5,
        "bbox3D": a.bbox3D_cam, "center_cam": a.center_cam, "dimensions": a.dimensions, "pose": a.R_cam, "depth": 6.0
    }]);
    match parse_predictions("pred.json", list.to_string().as_bytes()).unwrap() {
        Predictions::List(p) => assert_eq!((p.len(), p[0].score), (1, 0.5)),
        other => panic!("{other:?}"),
    }
    let file = serde_json::json!({"images": [image()], "categories": [], "annotations": [a]});
    assert!(matches!(
        parse_predictions("pred.json", file.to_string().as_bytes()).unwrap(),
        Predictions::Coco3d(_)
    ));
    let broken = serde_json::json!([{"image_id": 1, "category_id": 2, "score": "high", "bbox3D": a.bbox3D_cam}]);
    let e = parse_predictions("pred.json", broken.to_string().as_bytes())
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("pred.json: prediction entry 0: field `score`"),
        "{e}"
    );
}

/// The COCO3D val 2D detections LabelAny3D's evaluation ships, in their list form: every
/// image with its K, the detections of COCO3D's categories kept, OVMono3D's others (ids 94
/// and 97) left out and counted (counts from the file, by Python).
#[test]
fn the_shared_coco3d_val_detections_read_as_a_box_file() {
    let text = serde_json::to_vec(&shared("coco3d_val_oracle2d.json")).unwrap();
    let d = la3d_formats::boxes::parse_box_file("coco3d_val_oracle2d.json", &text, &|id| {
        Ok(format!("{id}.jpg"))
    })
    .unwrap();
    assert_eq!(d.images.len(), 2010);
    assert_eq!(d.images[0].file_path, "1000000.jpg");
    assert_eq!(
        d.left_out_categories,
        std::collections::BTreeMap::from([(94, 25), (97, 36)])
    );
    assert_eq!(d.annotations.len(), 5368 - 25 - 36);
    assert_eq!(d.categories.len(), 68);
    assert!(d
        .categories
        .iter()
        .all(|c| categories::by_name(&c.name).map(|k| u64::from(k.omni3d_id)) == Some(c.id)));
}
