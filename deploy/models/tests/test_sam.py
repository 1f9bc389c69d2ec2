"""The SAM server against `SamPredictor`'s own call: a random-weight ViT-B checkpoint of the
real architecture (loaded by `sam_model_registry`, as a user's `.pth` is), a COCO photo of
an odd size, three boxes; every mask equal pixel for pixel and every score to 1e-5. Boxes
that are not boxes are refused as bad input."""

from __future__ import annotations

import urllib.error

import numpy as np
import pytest

import tiny
from serving import BATCHED, at_once, batch_sizes, image_tensor, infer, photo, server as serve

BOXES = [[10.0, 12.0, 120.0, 150.0], [80.5, 40.0, 240.0, 180.0], [0.0, 0.0, 250.0, 186.0]]


@pytest.fixture(scope="module")
def sam(tmp_path_factory):
    d = tmp_path_factory.mktemp("sam")
    weights = d / "sam_vit_b.pth"
    tiny.write_sam_checkpoint(str(weights), seed=21)
    print(f"SAM ViT-B seeded 21 at {weights}")
    models = [{"name": "sam", "architecture": "sam-vit-b", "weights": str(weights)},
              {"name": "batched", "architecture": "sam-vit-b", "weights": str(weights), "options": BATCHED}]
    with serve(models, d) as base:
        yield base, weights


def boxes_tensor(boxes) -> dict:
    return {"name": "boxes", "shape": [len(boxes), 4], "datatype": "FP32",
            "data": [v for b in boxes for v in b]}


def assert_predictors_own(ours, weights, rgb, boxes):
    from segment_anything import SamPredictor, sam_model_registry

    predictor = SamPredictor(sam_model_registry["vit_b"](checkpoint=str(weights)).eval())
    predictor.set_image(rgb)
    assert ours["masks"].shape == (len(boxes), *rgb.shape[:2])
    for k, box in enumerate(boxes):
        masks, scores, _ = predictor.predict(box=np.array(box, dtype=np.float32), multimask_output=False)
        # Random weights put SAM's logits within a few tenths of its threshold: a mask of both
        # values, which any difference in resizing, padding or normalising would change.
        assert 0.0 < masks[0].mean() < 1.0, masks[0].mean()
        assert (ours["masks"][k] == masks[0]).all(), f"box {k}: {np.sum(ours['masks'][k] != masks[0])} pixels differ"
        assert abs(ours["scores"][k] - scores[0]) <= 1e-5, (ours["scores"][k], scores[0])


def test_masks_are_sam_predictors_own(sam):
    base, weights = sam
    rgb = photo(251, 187)
    ours, _ = infer(base, "sam", [image_tensor(rgb), boxes_tensor(BOXES)])
    assert_predictors_own(ours, weights, rgb, BOXES)


def test_concurrent_images_run_through_the_encoder_as_one_batch(sam):
    base, weights = sam
    cases = [(photo(251, 187), BOXES), (photo(160, 200), BOXES[:1]), (photo(90, 64)[:, ::-1].copy(), [[5.0, 5, 60, 50]])]
    answers = at_once([lambda c=c: infer(base, "batched", [image_tensor(c[0]), boxes_tensor(c[1])]) for c in cases])
    assert batch_sizes([a for _, a in answers]) == [3, 3, 3]
    for (rgb, boxes), (ours, _) in zip(cases, answers):
        assert_predictors_own(ours, weights, rgb, boxes)


@pytest.mark.parametrize("boxes", [[[10.0, 10.0, 5.0, 20.0]], [[1.0, 2.0, 3.0]], []])
def test_boxes_that_are_not_boxes_are_bad_input(sam, boxes):
    base, _ = sam
    tensor = boxes_tensor(boxes) if boxes and len(boxes[0]) == 4 else {
        "name": "boxes", "shape": [max(1, len(boxes)), 3 if boxes else 0], "datatype": "FP32",
        "data": [v for b in boxes for v in b]}
    with pytest.raises(urllib.error.HTTPError) as e:
        infer(base, "sam", [image_tensor(photo(64, 48)), tensor])
    assert e.value.code == 400, e.value.read()
