"""The MoGe servers against MoGe's own `infer()`: the same random-weight checkpoints of the
real architectures loaded by the package's own `from_pretrained`, the same photo (a COCO
image, its size no multiple of 14), the answers compared output by output; the focal that
la3d sends becomes `infer(fov_x=...)`; concurrent requests of one size run as one batch
and each answer is still its own image's; weights that do not exist stop the start with
the model's name; a model that answers NaN is a named error."""

from __future__ import annotations

import math
import urllib.error
import urllib.request
import json

import numpy as np
import pytest
import torch

import tiny
from serving import (BATCHED, at_once, batch_sizes, image_tensor, infer as infer_raw, photo, run_module,
                     server as serve, write_config)

TOKENS = 300
OPTIONS = {"num_tokens": TOKENS}


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    d = tmp_path_factory.mktemp("weights")
    paths = {"moge-1": d / "moge1.pt", "moge-2": d / "moge2.pt", "poisoned": d / "poisoned.pt"}
    tiny.write_checkpoint("moge-1", str(paths["moge-1"]), seed=11)
    tiny.write_checkpoint("moge-2", str(paths["moge-2"]), seed=12)
    tiny.write_checkpoint("moge-2", str(paths["poisoned"]), seed=13, poison=True)
    print(f"checkpoints seeded 11, 12, 13 in {d}")
    return paths


@pytest.fixture(scope="module")
def server(weights, tmp_path_factory):
    models = [
        {"name": "relative2", "architecture": "moge-2", "weights": str(weights["moge-2"]), "options": OPTIONS},
        {"name": "metric2", "architecture": "moge-2", "capability": "metric_depth",
         "weights": str(weights["moge-2"]), "options": OPTIONS},
        {"name": "relative1", "architecture": "moge-1", "weights": str(weights["moge-1"]), "options": OPTIONS},
        {"name": "poisoned", "architecture": "moge-2", "weights": str(weights["poisoned"]), "options": OPTIONS},
        {"name": "batched2", "architecture": "moge-2", "weights": str(weights["moge-2"]),
         "options": {**OPTIONS, **BATCHED}},
    ]
    with serve(models, tmp_path_factory.mktemp("moge-server")) as base:
        yield base


def infer(base: str, model: str, rgb: np.ndarray, outputs=(), focal_px=None):
    inputs = [image_tensor(rgb)]
    if focal_px is not None:
        inputs.append({"name": "focal_px", "shape": [1], "datatype": "FP32", "data": [focal_px]})
    return infer_raw(base, model, inputs, outputs)


def reference(weights: Path, architecture: str, rgb: np.ndarray, fov_x=None) -> dict:
    """MoGe's own loader and `infer()`, as its scripts call them."""
    if architecture == "moge-1":
        from moge.model.v1 import MoGeModel
    else:
        from moge.model.v2 import MoGeModel
    model = MoGeModel.from_pretrained(str(weights)).eval()
    image = torch.tensor(rgb / 255, dtype=torch.float32).permute(2, 0, 1)
    with torch.inference_mode():
        out = model.infer(image, num_tokens=TOKENS, use_fp16=False, fov_x=fov_x)
    return {k: v.numpy() for k, v in out.items()}


def assert_same(ours: np.ndarray, theirs: np.ndarray, name: str, tol: float) -> None:
    theirs = np.where(np.isfinite(theirs), theirs, np.nan) if theirs.dtype != bool else theirs
    assert ours.shape == theirs.shape, f"{name}: {ours.shape} vs {theirs.shape}"
    if theirs.dtype == bool:
        assert (ours == theirs).all(), f"{name}: {np.sum(ours != theirs)} pixels differ"
        return
    assert (np.isnan(ours) == np.isnan(theirs)).all(), f"{name}: invalid pixels differ"
    valid = ~np.isnan(theirs)
    scale = max(1.0, float(np.abs(theirs[valid]).max())) if valid.any() else 1.0
    worst = float(np.abs(ours[valid] - theirs[valid]).max()) if valid.any() else 0.0
    assert worst <= tol * scale, f"{name}: off by {worst} (scale {scale})"


@pytest.mark.parametrize("model,architecture,names", [
    ("relative2", "moge-2", ("depth", "intrinsics", "points", "mask", "normal")),
    ("relative1", "moge-1", ("depth", "intrinsics", "points", "mask")),
])
def test_relative_geometry_is_moges_own_infer(server, weights, model, architecture, names):
    rgb = photo(251, 187)
    ours, answer = infer(server, model, rgb, outputs=names)
    theirs = reference(weights[architecture], architecture, rgb)
    assert set(ours) == set(names)
    for name in names:
        assert_same(ours[name], theirs[name], name, 1e-5)
    # What la3d asks for when it names no output: depth and the intrinsics.
    default, _ = infer(server, model, rgb)
    assert set(default) == {"depth", "intrinsics"}
    assert_same(default["depth"], theirs["depth"], "depth", 1e-5)


def test_metric_depth_takes_the_known_focal_as_moges_fov(server, weights):
    rgb = photo(251, 187)
    focal = 230.0
    ours, _ = infer(server, "metric2", rgb, focal_px=focal)
    fov_x = math.degrees(2 * math.atan(251 / (2 * focal)))
    theirs = reference(weights["moge-2"], "moge-2", rgb, fov_x=fov_x)
    assert set(ours) == {"depth"}
    assert_same(ours["depth"], theirs["depth"], "depth", 1e-5)
    unknown, _ = infer(server, "metric2", rgb)
    assert_same(unknown["depth"], reference(weights["moge-2"], "moge-2", rgb)["depth"], "depth", 1e-5)


def test_concurrent_requests_of_one_size_run_as_one_batch(server, weights):
    images = [photo(251, 187)[:, ::-1].copy() if k % 2 else photo(251, 187) for k in range(3)]
    images = [np.clip(im.astype(int) + 7 * k, 0, 255).astype(np.uint8) for k, im in enumerate(images)]
    answers = at_once([lambda im=im: infer(server, "batched2", im) for im in images])
    assert batch_sizes([a for _, a in answers]) == [3, 3, 3]
    for im, (ours, _) in zip(images, answers):
        theirs = reference(weights["moge-2"], "moge-2", im)
        assert_same(ours["depth"], theirs["depth"], "depth", 1e-4)


def test_a_model_that_answers_nan_is_a_named_error(server):
    with pytest.raises(urllib.error.HTTPError) as e:
        infer(server, "poisoned", photo(64, 48))
    assert e.value.code == 500
    text = e.value.read().decode()
    assert "model_error: poisoned" in text, text


def test_a_bad_image_is_refused_as_bad_input(server):
    body = {"inputs": [{"name": "image", "shape": [1], "datatype": "BYTES", "data": ["bm90IGFuIGltYWdl"],
                        "parameters": {"content_type": "base64"}}]}
    request = urllib.request.Request(f"{server}/v2/models/relative2/infer", data=json.dumps(body).encode(),
                                     headers={"Content-Type": "application/json"})
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(request, timeout=60)
    assert e.value.code == 400, e.value.read()


def test_weights_that_do_not_exist_stop_the_start(tmp_path):
    config = tmp_path / "models.toml"
    write_config(config, [{"name": "depth", "architecture": "moge-2", "weights": str(tmp_path / "missing.pt"),
                           "options": OPTIONS}])
    done = run_module(config, "--check")
    assert done.returncode == 2, done
    assert "model 'depth'" in done.stderr and "missing.pt" in done.stderr and "no such file" in done.stderr


def test_weights_that_are_not_a_checkpoint_stop_the_start(tmp_path):
    bad = tmp_path / "broken.pt"
    bad.write_bytes(b"not a checkpoint")
    config = tmp_path / "models.toml"
    write_config(config, [{"name": "depth", "architecture": "moge-1", "weights": str(bad), "options": OPTIONS}])
    done = run_module(config, "--check")
    assert done.returncode == 3, done
    assert "model 'depth' (moge-1, weights" in done.stderr and "cannot load" in done.stderr, done.stderr


def test_an_unknown_architecture_or_option_is_named(tmp_path):
    config = tmp_path / "models.toml"
    config.write_text('[[models]]\nname = "m"\narchitecture = "moge-3"\nweights = "x/y"\n')
    done = run_module(config, "--check")
    assert done.returncode == 2 and "architecture 'moge-3'" in done.stderr, done.stderr
    config.write_text('[[models]]\nname = "m"\narchitecture = "moge-2"\nweights = "x/y"\n[models.options]\nsteps = 3\n')
    done = run_module(config, "--check")
    assert done.returncode == 2 and "['steps']" in done.stderr, done.stderr
