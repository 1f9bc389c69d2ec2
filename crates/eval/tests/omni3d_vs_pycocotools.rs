//! The 3D mode against pycocotools' COCOeval set up as Omni3D's evaluator, with an exact
//! 3D IoU and Omni3D's configured height rule (the truncated 2D box: `TRUNC_2D_BOXES`),
//! on ground truth of which a third lies across the image's edge, so that its truncated
//! and projected 2D boxes differ (fixture: scripts/fixtures/omni3d_eval.py).

use la3d_eval::omni3d::{evaluate_3d, Options};
use la3d_formats::coco3d::{parse_coco3d, parse_predictions};

#[test]
fn the_13_summary_numbers_match() {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/omni3d_eval.json");
    let f: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let gt = parse_coco3d("gt", f["gt"].to_string().as_bytes()).unwrap();
    let pred = parse_predictions("pred", f["pred"].to_string().as_bytes()).unwrap();
    let (report, _) = evaluate_3d(&gt, &pred, &Options::default());
    let ours = serde_json::to_value(&report.summary).unwrap();
    let theirs = f["summary"].as_object().unwrap();
    assert_eq!(theirs.len(), 13);
    for (key, want) in theirs {
        let got = ours[key].as_f64().unwrap();
        let want = want.as_f64().unwrap();
        assert!(
            (got - want).abs() < 1e-9,
            "{key}: la3d {got} vs pycocotools {want}"
        );
    }
    // The fixture covers ignored ground truth (visibility 0.2) and every depth range.
    assert!(report.ground_truth_ignored > 0);
    // And the 2D box rule matters on it: the projected box's height ignores other boxes
    // and gives another AP3D.
    let projected = Options {
        rules: la3d_eval::omni3d::IgnoreRules {
            box_2d: la3d_eval::omni3d::GroundTruthBox2d::Projected,
            ..Default::default()
        },
        ..Options::default()
    };
    let (other, _) = evaluate_3d(&gt, &pred, &projected);
    assert_ne!(other.ground_truth_ignored, report.ground_truth_ignored);
    let gap = (other.summary.AP - theirs["AP"].as_f64().unwrap()).abs();
    eprintln!("AP3D with the projected box's height: {gap} points from Omni3D's rule");
    assert!(gap > 0.1, "{gap}");
    assert!(["AP_near", "AP_medium", "AP_far"]
        .iter()
        .all(|k| theirs[*k].as_f64().unwrap() >= 0.0));
}
