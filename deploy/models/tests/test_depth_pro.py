"""The Depth Pro server against transformers' own Depth Pro: a random-weight checkpoint of
the real architecture (made small, written by `save_pretrained` and read back by
`from_pretrained` as a user's folder or hub id is), the package's image processor, model
and `post_process_depth_estimation` called directly on the same COCO photo; with la3d's
known focal given as the field of view the post-processing turns back into it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import tiny
from serving import BATCHED, at_once, batch_sizes, image_tensor, infer, photo, server as serve


@pytest.fixture(scope="module")
def depth_pro(tmp_path_factory):
    d = tmp_path_factory.mktemp("depth-pro")
    weights = d / "depth-pro"
    tiny.write_depth_pro(str(weights), seed=31)
    print(f"Depth Pro seeded 31 at {weights}")
    models = [{"name": "depth_pro", "architecture": "depth-pro", "weights": str(weights)},
              {"name": "batched", "architecture": "depth-pro", "weights": str(weights), "options": BATCHED}]
    with serve(models, d) as base:
        yield base, weights


def reference(weights, rgb, focal_px=None):
    from transformers import DepthProForDepthEstimation, DepthProImageProcessor

    processor = DepthProImageProcessor.from_pretrained(str(weights))
    model = DepthProForDepthEstimation.from_pretrained(str(weights)).eval()
    with torch.inference_mode():
        outputs = model(**processor(images=rgb, return_tensors="pt"))
    if focal_px is not None:
        fov = math.degrees(2 * math.atan(0.5 * rgb.shape[1] / focal_px))
        outputs.field_of_view = torch.full_like(outputs.field_of_view, fov)
    post = processor.post_process_depth_estimation(outputs, target_sizes=[rgb.shape[:2]])[0]
    return post["predicted_depth"].numpy(), float(post["focal_length"])


def request(rgb, focal_px):
    inputs = [image_tensor(rgb)]
    if focal_px is not None:
        inputs.append({"name": "focal_px", "shape": [1], "datatype": "FP32", "data": [focal_px]})
    return inputs


def test_concurrent_requests_run_as_one_batch_each_its_own_answer(depth_pro):
    from transformers import DepthProForDepthEstimation, DepthProImageProcessor

    base, weights = depth_pro
    # Random weights give a negative field of view, which clamps every depth of an image
    # with no known focal: two of the three know theirs, so their depths are compared.
    cases = [(photo(251, 187), 300.0), (photo(160, 120), 230.0), (photo(120, 160)[::-1].copy(), None)]
    answers = at_once([lambda c=c: infer(base, "batched", request(*c), outputs=("depth", "focal_px"))
                       for c in cases])
    assert batch_sizes([a for _, a in answers]) == [3, 3, 3]
    # The package's own call on the same batch: equal.
    processor = DepthProImageProcessor.from_pretrained(str(weights))
    model = DepthProForDepthEstimation.from_pretrained(str(weights)).eval()
    with torch.inference_mode():
        outputs = model(**processor(images=[rgb for rgb, _ in cases], return_tensors="pt"))
        for i, (rgb, focal_px) in enumerate(cases):
            if focal_px is not None:
                outputs.field_of_view[i] = math.degrees(2 * math.atan(0.5 * rgb.shape[1] / focal_px))
    own = processor.post_process_depth_estimation(outputs, target_sizes=[rgb.shape[:2] for rgb, _ in cases])
    for (rgb, focal_px), (ours, _), theirs in zip(cases, answers, own):
        depth = theirs["predicted_depth"].numpy()
        assert ours["depth"].shape == rgb.shape[:2]
        assert float(np.max(np.abs(ours["depth"] - depth) / depth)) <= 1e-5
        # Against each image alone: the batch's arithmetic differs in the last bits, which
        # the inverse the package takes at the end magnifies near zero disparity; the
        # disparity agrees to float noise.
        alone, focal = reference(weights, rgb, focal_px)
        spread = float(np.max(1 / alone))
        assert float(np.max(np.abs(1 / ours["depth"] - 1 / alone))) <= 1e-5 * spread
        assert abs(ours["focal_px"][0] - focal) <= 1e-4 * abs(focal)
        if focal_px is not None:
            assert spread > 1.0, "a known focal left every depth clamped: nothing compared"


@pytest.mark.parametrize("focal_px", [None, 230.0])
def test_depth_is_transformers_own(depth_pro, focal_px):
    base, weights = depth_pro
    rgb = photo(251, 187)
    ours, _ = infer(base, "depth_pro", request(rgb, focal_px), outputs=("depth", "focal_px"))
    depth, focal = reference(weights, rgb, focal_px)
    assert ours["depth"].shape == (187, 251)
    worst = float(np.max(np.abs(ours["depth"] - depth) / np.maximum(depth, 1e-6)))
    assert worst <= 1e-5, f"depth off by {worst} relative"
    assert abs(ours["focal_px"][0] - focal) <= 1e-4 * abs(focal), (ours["focal_px"], focal)
    if focal_px is not None:
        assert abs(focal - focal_px) <= 1e-3 * focal_px, "the known focal is the one used"
