"""Box conversions against real Omni3D annotations and PyTorch3D's boxes
(testdata/cuboid_conversion_cases.json), cameras against NumPy, COCO3D files."""

import copy
import json

import numpy as np
import pytest
from conftest import EVAL_FIXTURE, TESTDATA
from omni3d_eval import proj_box, trunc_box

import la3d

CUBOIDS = json.loads((TESTDATA / "cuboid_conversion_cases.json").read_text())["cases"]


@pytest.mark.parametrize("case", CUBOIDS, ids=[c["name"] for c in CUBOIDS])
def test_corners_reproduce_real_annotations(case):
    if "box3d_XYZWHL" in case:
        x, y, z, w, h, l = case["box3d_XYZWHL"]
        center, dims, r, stored = [x, y, z], [w, h, l], case["R"], case["bbox3D_cam"]
        tol = 5e-6  # the stored corners are float32
    else:
        a = case["annotation"]
        center, dims, r, stored = a["center_cam"], a["dimensions"], a["R_cam"], a["bbox3D_cam"]
        tol = max(2 * case["formula_residual"], 1e-7)
    corners = la3d.box_to_corners(center, dims, r, tolerance=1e-5)
    assert corners.shape == (8, 3)
    assert np.abs(corners - np.array(stored)).max() <= tol
    back_center, back_dims, back_r = la3d.corners_to_box(corners)
    np.testing.assert_allclose(back_center, center, atol=1e-9)
    np.testing.assert_allclose(back_dims, dims, atol=1e-9)
    np.testing.assert_allclose(back_r, r, atol=1e-5)


def test_conversions_take_batches_and_refuse_what_is_not_a_box():
    fixture = json.loads(EVAL_FIXTURE.read_text())
    anns = fixture["gt"]["annotations"][:20]
    corners = la3d.box_to_corners([a["center_cam"] for a in anns], [a["dimensions"] for a in anns],
                                  [a["R_cam"] for a in anns])
    np.testing.assert_allclose(corners, [a["bbox3D_cam"] for a in anns], atol=1e-9)
    center, dims, r = la3d.corners_to_box(corners)
    assert center.shape == dims.shape == (20, 3) and r.shape == (20, 3, 3)
    with pytest.raises(ValueError, match=r"box 0: R is not a rotation"):
        la3d.box_to_corners([0, 0, 5], [1, 1, 1], np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match=r"box 0: box dimensions must be finite and positive"):
        la3d.box_to_corners([0, 0, 5], [1, -1, 1], np.eye(3))
    skewed = corners[3].copy()
    skewed[0] += [0.3, 0, 0]
    with pytest.raises(ValueError, match=r"corners\[0\]"):
        la3d.corners_to_box(skewed)
    with pytest.raises(ValueError, match=r"center, dimensions and rotation hold 2, 1 and 1 boxes"):
        la3d.box_to_corners(np.zeros((2, 3)) + 5, [[1, 1, 1]], [np.eye(3)])


def test_cameras_project_as_k_does():
    K = np.array([[500.0, 0, 319.5], [0, 510.0, 239.5], [0, 0, 1]])
    rng = np.random.default_rng(8)
    points = rng.uniform(-3, 3, size=(50, 3)) + [0, 0, 8]
    pixels = la3d.project(K, points)
    want = (K @ points.T).T
    np.testing.assert_allclose(pixels, want[:, :2] / want[:, 2:], rtol=1e-12)
    np.testing.assert_allclose(la3d.unproject(K, pixels, points[:, 2]), points, rtol=1e-12)
    assert np.isnan(la3d.project(K, [0.0, 0.0, -1.0])).all()
    with pytest.raises(ValueError, match="K: intrinsics matrix must have zero skew"):
        la3d.project(np.array([[500.0, 3, 0], [0, 500, 0], [0, 0, 1]]), points)
    with pytest.raises(ValueError, match=r"points: expected \(3,\) or \(N, 3\)"):
        la3d.project(K, np.zeros((4, 2)))


def test_projected_boxes_are_omni3ds_2d_boxes():
    fixture = json.loads(EVAL_FIXTURE.read_text())
    K = np.array(fixture["gt"]["images"][0]["K"])
    anns = fixture["gt"]["annotations"]
    corners = np.array([a["bbox3D_cam"] for a in anns])
    proj = la3d.projected_boxes(K, corners)
    trunc = la3d.projected_boxes(K, corners, image_size=(640, 480))
    front = (corners[:, :, 2] > 0).all(axis=1)
    want_trunc = np.array([trunc_box(proj_box(c)) for c in corners])
    inside = front & (want_trunc[:, 2] > want_trunc[:, 0]) & (want_trunc[:, 3] > want_trunc[:, 1])
    assert inside.sum() > 100
    np.testing.assert_allclose(proj[front], [proj_box(c) for c in corners[front]], rtol=1e-12)
    np.testing.assert_allclose(trunc[inside], want_trunc[inside], rtol=1e-12)
    assert np.isnan(proj[~front]).all() and np.isnan(trunc[~inside]).all()
    assert (proj[inside] != trunc[inside]).any()
    behind = corners[0] - [0, 0, corners[0][:, 2].min() + 0.5]
    assert np.isnan(la3d.projected_boxes(K, behind)).all()


def test_coco3d_files_round_trip_and_bad_fields_are_named(tmp_path):
    fixture = json.loads(EVAL_FIXTURE.read_text())
    data = la3d.read_coco3d(fixture["gt"])
    assert len(data["annotations"]) == len(fixture["gt"]["annotations"])
    path = tmp_path / "out.json"
    written = la3d.write_coco3d(data, path)
    assert written == path.stat().st_size > 0
    again = la3d.read_coco3d(path)
    assert again == data
    assert la3d.evaluate(path, fixture["pred"])["AP"] == la3d.evaluate(fixture["gt"], fixture["pred"])["AP"]
    bad = copy.deepcopy(fixture["gt"])
    bad["annotations"][4]["dimensions"] = "tall"
    with pytest.raises(ValueError, match=r"annotation.*dimensions"):
        la3d.write_coco3d(bad, tmp_path / "bad.json")
    assert not (tmp_path / "bad.json").exists()
