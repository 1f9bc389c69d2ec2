"""`la3d.box3d_overlap` against PyTorch3D's own test cases and an independent half-space
intersection (scipy's Qhull: scripts/eval_vs_pycocotools.py `overlap3d`) on random boxes."""

import json
import threading
import time

import numpy as np
import pytest
from conftest import TESTDATA
from eval_vs_pycocotools import overlap3d

import la3d

CASES = json.loads((TESTDATA / "iou_box3d_cases.json").read_text())["cases"]


@pytest.mark.parametrize("case", CASES, ids=[c["name"] for c in CASES])
def test_pytorch3d_cases(case):
    a, b = np.array(case["box1"]), np.array(case["box2"])
    for x, y in [(a, b), (b, a)]:
        if case.get("expect_error"):
            # PyTorch3D's messages: "Plane vertices are not coplanar", "Planes have zero areas".
            wanted = "not coplanar" if "not coplanar" in case["expect_error"] else "zero areas"
            with pytest.raises(ValueError, match=wanted):
                la3d.box3d_overlap(x[None], y[None])
            continue
        vol, iou = la3d.box3d_overlap(x[None], y[None])
        assert vol.shape == iou.shape == (1, 1)
        if case.get("iou") is not None and case.get("atol_iou") is not None:
            assert abs(iou[0, 0] - case["iou"]) <= case["atol_iou"], (iou, case["iou"])
        if case.get("vol") is not None and case.get("atol_vol") is not None:
            assert abs(vol[0, 0] - case["vol"]) <= case["atol_vol"], (vol, case["vol"])


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def random_boxes(rng, n, spread):
    centers = rng.uniform(-spread, spread, size=(n, 3)) + [0, 0, 10]
    dims = rng.uniform(0.3, 3.0, size=(n, 3))
    rotations = np.stack([random_rotation(rng) for _ in range(n)])
    return la3d.box_to_corners(centers, dims, rotations)


def test_random_boxes_match_a_half_space_intersection():
    seed = 20261224
    print(f"seed {seed}")
    rng = np.random.default_rng(seed)
    a, b = random_boxes(rng, 12, 1.0), random_boxes(rng, 10, 1.0)
    vol, iou = la3d.box3d_overlap(a, b)
    assert vol.shape == iou.shape == (12, 10)
    overlapping = 0
    for i in range(12):
        for j in range(10):
            ref_vol, ref_iou = overlap3d(a[i], b[j])
            assert abs(vol[i, j] - ref_vol) <= 1e-9 * max(1.0, ref_vol), (i, j, vol[i, j], ref_vol)
            assert abs(iou[i, j] - ref_iou) <= 1e-9, (i, j, iou[i, j], ref_iou)
            overlapping += ref_vol > 0
    # The case tests something: most pairs meet, some do not.
    assert 60 <= overlapping < 120, overlapping


def test_any_array_of_numbers_is_read_as_float64():
    rng = np.random.default_rng(3)
    a = random_boxes(rng, 3, 0.5)
    want = la3d.box3d_overlap(a, a)
    for other in (a.astype(np.float32).astype(np.float64), a.tolist()):
        got = la3d.box3d_overlap(other, a)
        np.testing.assert_allclose(got[1], want[1], atol=1e-6)
    got = la3d.box3d_overlap(a.astype(np.float32), a.astype(np.float32))
    np.testing.assert_allclose(got[1], want[1], atol=1e-5)
    np.testing.assert_allclose(np.diag(want[1]), 1.0, atol=1e-12)
    vol, iou = la3d.box3d_overlap(np.zeros((0, 8, 3)), a)
    assert vol.shape == iou.shape == (0, 3)


def test_bad_input_names_the_argument():
    a = random_boxes(np.random.default_rng(4), 2, 0.5)
    with pytest.raises(ValueError, match=r"boxes2: expected corners of shape \(N, 8, 3\)"):
        la3d.box3d_overlap(a, a[:, :6])
    nan = a.copy()
    nan[1, 3, 2] = np.nan
    with pytest.raises(ValueError, match=r"boxes1\[1\]: corner 3 is not finite"):
        la3d.box3d_overlap(nan, a)
    with pytest.raises(TypeError, match="boxes1: not an array of numbers"):
        la3d.box3d_overlap([["a"] * 3] * 8, a)
    flat = a.copy()
    flat[0, :] = flat[0, 0]
    with pytest.raises(ValueError, match=r"boxes2\[0\]: .*zero areas"):
        la3d.box3d_overlap(a, flat)
    with pytest.raises(ValueError, match="eps"):
        la3d.box3d_overlap(a, a, eps=float("nan"))


def test_the_gil_is_released_while_pairs_are_computed():
    # Overlapping boxes, so that every pair is clipped (no early exit).
    a = random_boxes(np.random.default_rng(5), 200, 0.3)
    span = {}

    def run():
        span["start"] = time.perf_counter()
        la3d.box3d_overlap(a, a)
        span["end"] = time.perf_counter()

    thread = threading.Thread(target=run)
    ticks = []
    thread.start()
    while thread.is_alive():
        ticks.append(time.perf_counter())
    thread.join()
    length = span["end"] - span["start"]
    middle = [t for t in ticks if span["start"] + 0.2 * length < t < span["end"] - 0.2 * length]
    # Holding the GIL for the call, this thread could not run Python in its middle.
    assert length > 0.02, f"the call took {length:.4f} s: too short to tell"
    assert len(middle) > 100, f"{len(middle)} ticks in the middle of a {length:.3f} s call"
