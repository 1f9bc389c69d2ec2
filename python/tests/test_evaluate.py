"""`la3d.evaluate` against pycocotools' COCOeval set up as Omni3D's evaluator with an exact
3D IoU (scripts/eval_vs_pycocotools.py): the repository's fixture and random cases, and
the relative metric against the authors' scan written here in NumPy."""

import contextlib
import copy
import io
import json

import numpy as np
import pytest
from conftest import EVAL_FIXTURE
from eval_vs_pycocotools import iou3d
from omni3d_eval import make_case, reference_summary
from pycocotools.coco import COCO

import la3d

FIXTURE = json.loads(EVAL_FIXTURE.read_text())
# la3d's summary names and Omni3D's.
NAMES = {"AP": "AP", "AP15": "AP15", "AP25": "AP25", "AP50": "AP50", "APn": "AP_near", "APm": "AP_medium",
         "APf": "AP_far", "AR1": "AR1", "AR10": "AR10", "AR100": "AR100", "ARn": "AR_near", "ARm": "AR_medium",
         "ARf": "AR_far"}


def assert_summary(result, reference):
    assert len(reference) == 13
    for ours, theirs in NAMES.items():
        assert abs(result[ours] - reference[theirs]) <= 1e-9, (ours, result[ours], reference[theirs])
    want = [reference[theirs] / 100 if reference[theirs] >= 0 else -1.0 for theirs in NAMES.values()]
    np.testing.assert_allclose(result["stats"], want, atol=1e-11)


def test_the_fixture_matches_pycocotools_run_now():
    reference = reference_summary(FIXTURE["gt"], FIXTURE["pred"])
    result = la3d.evaluate(FIXTURE["gt"], FIXTURE["pred"])
    assert_summary(result, reference)
    assert_summary(result, FIXTURE["summary"])
    assert result["ground_truth_ignored"] > 0
    for c in FIXTURE["gt"]["categories"]:
        assert f"AP-{c['name']}" in result
    assert {row["name"] for row in result["per_category"]} == {c["name"] for c in FIXTURE["gt"]["categories"]}


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_random_cases_match_pycocotools(seed):
    print(f"seed {seed}")
    gt, preds = make_case(np.random.default_rng(seed), n_images=25)
    assert_summary(la3d.evaluate(gt, preds), reference_summary(gt, preds))


def coco(dataset):
    with contextlib.redirect_stdout(io.StringIO()):
        c = COCO()
        c.dataset = copy.deepcopy(dataset)
        c.createIndex()
    return c


def test_every_form_of_input_gives_the_same_answer(tmp_path):
    gt, preds = FIXTURE["gt"], FIXTURE["pred"]
    want = la3d.evaluate(gt, preds)
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    (tmp_path / "pred.json").write_text(json.dumps(preds))
    coco_gt = coco(gt)
    # What Omni3D's flow hands its evaluator: results loaded onto the ground truth.
    with contextlib.redirect_stdout(io.StringIO()):
        coco_dt = coco_gt.loadRes(copy.deepcopy(preds))
    numpy_preds = [dict(p, bbox3D=np.array(p["bbox3D"], np.float32).astype(np.float64), score=np.float64(p["score"]))
                   for p in preds]
    for g, p in [
        (tmp_path / "gt.json", tmp_path / "pred.json"),
        (str(tmp_path / "gt.json"), preds),
        (json.dumps(gt).encode(), json.dumps(preds).encode()),
        (coco_gt, coco_dt),
        (coco_gt, preds),
    ]:
        got = la3d.evaluate(g, p)
        for key in NAMES:
            assert got[key] == want[key], (key, type(g), type(p))
    # NumPy values in the records are read as numbers.
    got = la3d.evaluate(gt, numpy_preds)
    assert abs(got["AP"] - want["AP"]) < 1e-3


def test_the_omni3deval_flow():
    gt, preds = FIXTURE["gt"], FIXTURE["pred"]
    e = la3d.Omni3Deval(coco(gt), preds, iouType="bbox", mode="3D")
    e.evaluate()
    e.accumulate()
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        e.summarize()
    lines = out.getvalue().splitlines()
    assert len(lines) == 13 and "IoU=0.05:0.50" in lines[0] and "depth=  near" in lines[4]
    assert_summary({**e.results, "stats": e.stats}, FIXTURE["summary"])
    with pytest.raises(ValueError, match="mode"):
        la3d.Omni3Deval(gt, preds, mode="2D")


def relative_reference(gt, preds, step=0.1):
    """The authors' relative metric: per image, the scale of the scan step, 2 step, ...,
    3.5 (strict improvements from 1) maximising the mean 3D IoU of the predictions paired
    by 2D IoU > 0.75 with a ground-truth box (any category), applied to the image's
    predictions; then Omni3D's summary."""
    def iou2d(a, b):
        w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
        h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
        inter = w * h
        union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
        return inter / union if union > 0 else 0.0

    gts = {}
    for a in gt["annotations"]:
        gts.setdefault(a["image_id"], []).append(a)
    scan = [k / (1 / step) for k in range(1, int(np.floor(3.5 * (1 / step) + 1e-9)) + 1)]
    scaled = copy.deepcopy(preds)
    by_image = {}
    for p in scaled:
        by_image.setdefault(p["image_id"], []).append(p)
    for image, ps in by_image.items():
        pairs = []
        for p in ps:
            pb = [p["bbox"][0], p["bbox"][1], p["bbox"][0] + p["bbox"][2], p["bbox"][1] + p["bbox"][3]]
            best = None
            for g in gts.get(image, []):
                v = iou2d(pb, g["bbox2D_trunc"])
                if best is None or v > best[1]:
                    best = (g, v)
            if best and best[1] > 0.75:
                pairs.append((p, best[0]))
        if not pairs:
            continue

        def mean_iou(s):
            return np.mean([iou3d(np.array(p["bbox3D"]) * s, g["bbox3D_cam"]) for p, g in pairs])

        best_s, best = 1.0, mean_iou(1.0)
        for s in scan:
            v = mean_iou(s)
            if v > best:
                best_s, best = s, v
        for p in ps:
            p["bbox3D"] = (np.array(p["bbox3D"]) * best_s).tolist()
    return reference_summary(gt, scaled)


def test_the_relative_metric_matches_the_authors_scan():
    seed = 21
    print(f"seed {seed}")
    gt, preds = make_case(np.random.default_rng(seed), n_images=12)
    rng = np.random.default_rng(seed + 1)
    # Each image's predictions off by one scale, which the metric should take out.
    scales = {img["id"]: float(rng.uniform(0.6, 1.6)) for img in gt["images"]}
    for p in preds:
        p["bbox3D"] = (np.array(p["bbox3D"]) * scales[p["image_id"]]).tolist()
    result = la3d.evaluate(gt, preds, relative=True)
    assert_summary(result, relative_reference(gt, preds))
    assert result["relative"]["images_with_pairs"] > 0
    plain = la3d.evaluate(gt, preds)
    assert result["AP"] > plain["AP"]


def test_bad_input_is_named():
    gt, preds = FIXTURE["gt"], copy.deepcopy(FIXTURE["pred"])
    bad = copy.deepcopy(preds)
    bad[3]["bbox3D"][2][1] = float("nan")
    with pytest.raises(ValueError, match=r"predictions\[3\]\.bbox3D\[2\]\[1\]: not a finite number"):
        la3d.evaluate(gt, bad)
    bad = copy.deepcopy(preds)
    bad[5]["bbox3D"] = bad[5]["bbox3D"][:7]
    with pytest.raises(ValueError, match=r"predictions.*5.*bbox3D"):
        la3d.evaluate(gt, bad)
    bad = copy.deepcopy(preds)
    bad[7]["image_id"] = 999999
    with pytest.raises(ValueError, match=r"predictions: 1 of \d+ name an image that gt does not have \(first: prediction 7, image_id 999999\)"):
        la3d.evaluate(gt, bad)
    assert la3d.evaluate(gt, bad, unknown_images="miss")["unmatched_predictions"]["no_image"] == 1
    broken = copy.deepcopy(gt)
    del broken["annotations"][2]["bbox3D_cam"]
    with pytest.raises(ValueError, match=r"gt.*annotation.*bbox3D_cam"):
        la3d.evaluate(broken, preds)
    with pytest.raises(FileNotFoundError, match="no-such.json"):
        la3d.evaluate("no-such.json", preds)
    with pytest.raises(ValueError, match="categories"):
        la3d.evaluate(gt, preds, categories="some")
    with pytest.raises(ValueError, match="relative_scale_step"):
        la3d.evaluate(gt, preds, relative=True, relative_scale_step=0)
    with pytest.raises(TypeError, match="predictions: a object is not JSON data"):
        la3d.evaluate(gt, [object()])
