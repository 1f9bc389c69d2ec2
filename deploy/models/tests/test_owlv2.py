"""The detection server against transformers' own OWLv2 call: `Owlv2ForObjectDetection`
and its processor made narrow with random weights (seeded), saved by `save_pretrained`
and loaded by `from_pretrained`; a COCO photo that is not square (OWLv2 pads it), two
category names. Every box, score and label equal to the processor's post-processing read
against the padded square, the highest scores first."""

from __future__ import annotations

import urllib.error

import numpy as np
import pytest
import torch

import tiny
from serving import BATCHED, at_once, batch_sizes, image_tensor, infer, photo, server as serve


@pytest.fixture(scope="module")
def owl(tmp_path_factory):
    d = tmp_path_factory.mktemp("owlv2")
    tiny.write_owlv2(str(d / "owlv2"), seed=61)
    print(f"OWLv2 seeded 61 at {d / 'owlv2'}")
    models = [{"name": "detect", "architecture": "owlv2", "weights": str(d / "owlv2"),
               "options": {"threshold": 0.1, "max_detections": 5}},
              {"name": "batched", "architecture": "owlv2", "weights": str(d / "owlv2"),
               "options": {"threshold": 0.1, "max_detections": 5, **BATCHED}}]
    with serve(models, d) as base:
        yield base, d / "owlv2"


def names(*values) -> dict:
    return {"name": "categories", "shape": [len(values)], "datatype": "BYTES", "data": list(values)}


def assert_owlv2s_own(ours, weights, rgb):
    from PIL import Image
    from transformers import Owlv2ForObjectDetection, Owlv2Processor

    processor = Owlv2Processor.from_pretrained(str(weights))
    model = Owlv2ForObjectDetection.from_pretrained(str(weights)).eval()
    inputs = processor(text=[["a photo of a chair", "a photo of a person"]], images=Image.fromarray(rgb),
                       return_tensors="pt")
    with torch.no_grad():
        outputs = model(**inputs)
    side = max(rgb.shape[:2])
    (own,) = processor.post_process_grounded_object_detection(outputs=outputs, threshold=0.1,
                                                              target_sizes=torch.tensor([[side, side]]))
    order = np.argsort(-own["scores"].numpy(), kind="stable")[:5]
    assert len(order) == 5, "random weights left fewer than 5 detections to compare"
    assert ours["boxes"].shape == (5, 4)
    assert np.abs(ours["boxes"] - own["boxes"].numpy()[order]).max() <= 1e-3
    assert np.abs(ours["scores"] - own["scores"].numpy()[order]).max() <= 1e-6
    assert (ours["labels"] == own["labels"].numpy()[order]).all()
    assert set(ours["labels"].tolist()) <= {0.0, 1.0}


def test_boxes_are_owlv2s_own(owl):
    base, weights = owl
    rgb = photo(120, 90)
    ours, _ = infer(base, "detect", [image_tensor(rgb), names("chair", "person")])
    assert_owlv2s_own(ours, weights, rgb)


def test_photos_asked_for_the_same_names_run_as_one_batch(owl):
    base, weights = owl
    photos = [photo(120, 90), photo(80, 100), photo(100, 100)[:, ::-1].copy()]
    answers = at_once([lambda rgb=rgb: infer(base, "batched", [image_tensor(rgb), names("chair", "person")])
                       for rgb in photos])
    assert batch_sizes([a for _, a in answers]) == [3, 3, 3]
    for rgb, (ours, _) in zip(photos, answers):
        assert_owlv2s_own(ours, weights, rgb)


@pytest.mark.parametrize("bad", [(), ("",), ("ch\u0000air",)])
def test_names_that_are_not_names_are_bad_input(owl, bad):
    base, _ = owl
    tensor = names(*bad) if bad else {"name": "categories", "shape": [0], "datatype": "BYTES", "data": []}
    with pytest.raises(urllib.error.HTTPError) as e:
        infer(base, "detect", [image_tensor(photo(64, 48)), tensor])
    assert e.value.code == 400, e.value.read()
