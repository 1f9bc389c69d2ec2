"""The matcher server against kornia's own `LoFTR` call: LoFTR's full architecture with
random weights (seeded), saved as LoFTR's `.ckpt` files are; two views of a COCO photo.
The coarse threshold is lowered to 0 so that random weights leave matches to compare
(what survives is LoFTR's mutual nearest neighbours). Every match and confidence equal."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

import tiny
from serving import BATCHED, at_once, batch_sizes, image_tensor, infer, photo, server as serve


@pytest.fixture(scope="module")
def loftr(tmp_path_factory):
    d = tmp_path_factory.mktemp("loftr")
    weights = d / "loftr.ckpt"
    tiny.write_loftr_checkpoint(str(weights), seed=31)
    print(f"LoFTR seeded 31 at {weights}")
    models = [{"name": "matcher", "architecture": "loftr", "weights": str(weights), "options": {"threshold": 0.0}},
              {"name": "small", "architecture": "loftr", "weights": str(weights),
               "options": {"threshold": 0.0, "max_side": 80}},
              {"name": "batched", "architecture": "loftr", "weights": str(weights),
               "options": {"threshold": 0.0, **BATCHED}}]
    with serve(models, d) as base:
        yield base, weights


def kornias_own(weights, query, reference):
    import kornia
    import kornia.feature as KF

    config = copy.deepcopy(KF.loftr.loftr.default_cfg)
    config["match_coarse"]["thr"] = 0.0
    model = KF.LoFTR(pretrained=None, config=config)
    model.load_state_dict(torch.load(weights)["state_dict"])
    model.eval()
    grey = lambda rgb: kornia.color.rgb_to_grayscale(torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255.0)
    with torch.inference_mode():
        return model({"image0": grey(query), "image1": grey(reference)})


def test_matches_are_kornias_own(loftr):
    base, weights = loftr
    query = photo(160, 120)
    reference = np.ascontiguousarray(photo(200, 150)[20:140, 30:190])
    ours, _ = infer(base, "matcher", [image_tensor(query, "query"), image_tensor(reference, "reference")])
    own = kornias_own(weights, query, reference)
    expected = torch.cat([own["keypoints0"], own["keypoints1"]], dim=1).numpy()
    assert len(expected) > 0, "random weights left no match to compare"
    assert ours["matches"].shape == expected.shape, (ours["matches"].shape, expected.shape)
    assert np.abs(ours["matches"] - expected).max() <= 1e-3, np.abs(ours["matches"] - expected).max()
    assert np.abs(ours["confidence"] - own["confidence"].numpy()).max() <= 1e-6
    # Query pixels in the query, reference pixels in the reference.
    assert (ours["matches"][:, :2] >= 0).all() and (ours["matches"][:, 0] < 160).all()
    assert (ours["matches"][:, 3] < 120).all()


def test_pairs_of_one_size_run_as_one_batch_each_its_own_matches(loftr):
    base, weights = loftr
    pairs = [(photo(160, 120), np.ascontiguousarray(photo(200, 150)[k * 10:120 + k * 10, 30:190])) for k in range(3)]
    answers = at_once([lambda p=p: infer(base, "batched", [image_tensor(p[0], "query"),
                                                            image_tensor(p[1], "reference")]) for p in pairs])
    assert batch_sizes([a for _, a in answers]) == [3, 3, 3]
    for (query, reference), (ours, _) in zip(pairs, answers):
        own = kornias_own(weights, query, reference)
        expected = torch.cat([own["keypoints0"], own["keypoints1"]], dim=1).numpy()
        assert len(expected) > 0 and ours["matches"].shape == expected.shape, (ours["matches"].shape, expected.shape)
        assert np.abs(ours["matches"] - expected).max() <= 1e-3
        assert np.abs(ours["confidence"] - own["confidence"].numpy()).max() <= 1e-6


def test_max_side_matches_the_shrunk_views_in_the_full_ones_pixels(loftr):
    from PIL import Image

    base, weights = loftr
    query, reference = photo(160, 120), photo(120, 160)
    ours, _ = infer(base, "small", [image_tensor(query, "query"), image_tensor(reference, "reference")])
    own = kornias_own(weights, np.asarray(Image.fromarray(query).resize((80, 60), Image.BOX)),
                      np.asarray(Image.fromarray(reference).resize((60, 80), Image.BOX)))
    expected = torch.cat([own["keypoints0"], own["keypoints1"]], dim=1).numpy() * 2.0
    assert len(expected) > 0 and ours["matches"].shape == expected.shape
    assert np.abs(ours["matches"] - expected).max() <= 1e-3


def test_a_missing_view_is_bad_input(loftr):
    import urllib.error

    base, _ = loftr
    with pytest.raises(urllib.error.HTTPError) as e:
        infer(base, "matcher", [image_tensor(photo(64, 48), "query")])
    assert e.value.code == 400
    assert "reference" in e.value.read().decode()
