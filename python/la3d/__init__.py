"""la3d for Python: 3D-box evaluation as Omni3D's evaluator computes it, PyTorch3D's
``box3d_overlap`` with an exact float64 intersection, box and camera conversions on NumPy
arrays, COCO3D files, and a client of a la3d coordinator.

Nothing here imports torch, detectron2 or PyTorch3D. Arrays may be anything NumPy reads
(lists, NumPy arrays, CPU torch tensors); they are read as float64.
"""

from __future__ import annotations

import json
import math
import os
import time
from typing import Any, Dict, Optional, Tuple, Union

import numpy as np

from . import _la3d
from ._errors import ApiError, Error, Unreachable

__version__: str = _la3d.__version__

__all__ = [
    "ApiError",
    "Client",
    "Error",
    "Omni3Deval",
    "Unreachable",
    "box3d_overlap",
    "box_to_corners",
    "corners_to_box",
    "evaluate",
    "project",
    "projected_boxes",
    "read_coco3d",
    "unproject",
    "write_coco3d",
]

PathLike = Union[str, "os.PathLike[str]"]

# Omni3D's summary names (`Omni3DEvaluator`'s results and `Omni3Deval.stats` order) and
# the field of la3d's report each is.
_OMNI3D_KEYS = [
    ("AP", "AP"),
    ("AP15", "AP15"),
    ("AP25", "AP25"),
    ("AP50", "AP50"),
    ("APn", "AP_near"),
    ("APm", "AP_medium"),
    ("APf", "AP_far"),
    ("AR1", "AR1"),
    ("AR10", "AR10"),
    ("AR100", "AR100"),
    ("ARn", "AR_near"),
    ("ARm", "AR_medium"),
    ("ARf", "AR_far"),
]


def _plain(value: Any) -> Any:
    """What json cannot write itself: NumPy arrays and scalars, tensors."""
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"a {type(value).__name__} is not JSON data")


def _non_finite_at(value: Any, at: str) -> Optional[str]:
    if isinstance(value, float) and not math.isfinite(value):
        return at
    if isinstance(value, dict):
        for k, v in value.items():
            found = _non_finite_at(v, f"{at}.{k}")
            if found:
                return found
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            found = _non_finite_at(v, f"{at}[{i}]")
            if found:
                return found
    elif hasattr(value, "tolist"):
        return _non_finite_at(value.tolist(), at)
    return None


def _json(name: str, value: Any) -> bytes:
    try:
        return json.dumps(value, default=_plain, allow_nan=False, separators=(",", ":")).encode()
    except ValueError:
        at = _non_finite_at(value, name)
        raise ValueError(f"{at or name}: not a finite number (JSON has no NaN or infinity)") from None
    except TypeError as e:
        raise TypeError(f"{name}: {e}") from None


def _dataset(value: Any) -> Any:
    """A pycocotools ``COCO`` (or Omni3D's subclass) as its dataset dict."""
    dataset = getattr(value, "dataset", None)
    return dataset if isinstance(dataset, dict) else value


def _source(value: Any, predictions: bool = False) -> Any:
    """A path or bytes as they are; anything else as JSON-like values, which the native
    side reads directly (and through :func:`_json` where they are not plain)."""
    if isinstance(value, (str, os.PathLike, bytes)):
        return value
    if isinstance(value, (bytearray, memoryview)):
        return bytes(value)
    value = _dataset(value)
    if predictions and isinstance(value, dict):
        anns = value.get("annotations")
        # `COCO.loadRes` of Omni3D results: an object of images and categories whose
        # annotations are the prediction list, not COCO3D ground-truth records.
        if isinstance(anns, list) and anns and isinstance(anns[0], dict) and "bbox3D_cam" not in anns[0]:
            value = anns
    return value


def evaluate(
    gt: Any,
    predictions: Any,
    relative: bool = False,
    *,
    relative_scale_step: float = 0.1,
    categories: str = "all",
    gt_box_2d: str = "truncated",
    match_images: str = "id",
    match_categories: str = "id",
    per_object: bool = False,
    unknown_images: str = "raise",
) -> Dict[str, Any]:
    """AP3D / AR3D of `predictions` against `gt` by Omni3D's protocol (IoU thresholds 0.05
    to 0.50, near / medium / far depth ranges, Omni3D's ignore rules), or with
    ``relative=True`` LabelAny3D's relative metric (each image's predictions scaled by the
    best of the scan ``step, 2 step, ... 3.5`` first).

    `gt`: a COCO3D / Omni3D file's path, its dict, or a pycocotools ``COCO`` / Omni3D
    object. `predictions`: a path, an Omni3D prediction list (what Cube R-CNN's inference
    writes), a COCO3D dict, or a ``COCO`` from ``loadRes``. `categories`: ``"all"`` or
    ``"coco3d"`` (the 70 of COCO3D's evaluation). `gt_box_2d`: the ground truth's 2D box
    for the height rule and the relative pairing, ``"truncated"`` (Omni3D's
    ``TRUNC_2D_BOXES``) or ``"projected"``. `match_images`: ``"id"`` or
    ``"coco_image_id"``; `match_categories`: ``"id"`` or ``"name"``. A prediction whose
    image the ground truth lacks raises ``ValueError`` (as pycocotools' ``loadRes``
    refuses it) unless ``unknown_images="miss"``, which scores it as a miss; a prediction
    of a category the ground truth lacks is left out (as ``params.catIds`` leaves it) and
    counted in ``unmatched_predictions``.

    Returns Omni3D's keys (``AP``, ``AP15``, ``AP25``, ``AP50``, ``APn``, ``APm``,
    ``APf``, x100, and ``AP-<category>``, NaN for a category without ground truth), the
    recalls (``AR1`` ... ``ARf``, ``AR3D``), ``stats`` (``Omni3Deval.stats``: the 13
    numbers as fractions), ``per_category`` rows, the counts, and ``per_object`` rows when
    asked.
    """
    report = _la3d.evaluate(
        _source(gt),
        _source(predictions, predictions=True),
        relative=bool(relative),
        relative_scale_step=float(relative_scale_step),
        categories=categories,
        gt_box_2d=gt_box_2d,
        match_images=match_images,
        match_categories=match_categories,
        per_object=bool(per_object),
    )
    if unknown_images not in ("raise", "miss"):
        raise ValueError(f'unknown_images: {unknown_images!r} is not "raise" or "miss"')
    missing = report["unmatched_predictions"]
    if unknown_images == "raise" and missing["no_image"]:
        index, image = missing["first_no_image"]
        raise ValueError(
            f"predictions: {missing['no_image']} of {missing['predictions']} name an image that gt does not have "
            f"(first: prediction {index}, image_id {image}); unknown_images=\"miss\" scores them as misses, "
            f"match_images=\"coco_image_id\" joins files numbered differently"
        )
    summary = report["summary"]
    out: Dict[str, Any] = {key: summary[field] for key, field in _OMNI3D_KEYS}
    out["AR3D"] = summary["AR3D"]
    for row in report["categories"]:
        out[f"AP-{row['name']}"] = row["ap3d"] if row["ap3d"] >= 0 else float("nan")
    out["stats"] = np.array([v / 100 if v >= 0 else v for v in (summary[f] for _, f in _OMNI3D_KEYS)])
    out["per_category"] = report["categories"]
    for key in ("ground_truth", "ground_truth_ignored", "predictions", "unmatched_predictions", "disagreements"):
        out[key] = report[key]
    if "relative" in report:
        out["relative"] = report["relative"]
    if per_object:
        out["per_object"] = report["per_object"]
    return out


class Omni3Deval:
    """Omni3D's ``Omni3Deval`` flow in 3D mode::

        E = la3d.Omni3Deval(coco_gt, coco_dt)   # COCO objects, dicts or paths
        E.evaluate(); E.accumulate(); E.summarize()
        E.stats                                 # the 13 numbers, as Omni3D's

    ``evaluate`` computes everything (``accumulate`` is kept for the flow); ``summarize``
    prints Omni3D's lines. Only ``mode="3D"`` and the default parameters are supported:
    the area ranges, IoU thresholds and maxDets of Omni3D's configuration. ``results``
    holds the dict :func:`evaluate` returns.
    """

    def __init__(self, cocoGt: Any = None, cocoDt: Any = None, iouType: str = "bbox", mode: str = "3D", eval_prox: bool = False, **options: Any):
        if mode != "3D":
            raise ValueError(f"mode: la3d evaluates 3D boxes only, not {mode!r}")
        if eval_prox:
            raise ValueError("eval_prox: the proximity evaluation (Omni3D's in-the-wild protocol) is not supported")
        self.cocoGt, self.cocoDt, self.iouType, self.mode = cocoGt, cocoDt, iouType, mode
        self.options = options
        self.results: Optional[Dict[str, Any]] = None
        self.stats = np.zeros(13)

    def evaluate(self) -> None:
        self.results = evaluate(self.cocoGt, self.cocoDt, **self.options)
        self.stats = self.results["stats"]

    def accumulate(self) -> None:
        if self.results is None:
            raise RuntimeError("call evaluate() first")

    def summarize(self) -> None:
        if self.results is None:
            raise RuntimeError("call evaluate() first")
        lines = [
            ("Average Precision", "(AP)", "0.05:0.50", "all", 100),
            ("Average Precision", "(AP)", "0.15", "all", 100),
            ("Average Precision", "(AP)", "0.25", "all", 100),
            ("Average Precision", "(AP)", "0.50", "all", 100),
            ("Average Precision", "(AP)", "0.05:0.50", "near", 100),
            ("Average Precision", "(AP)", "0.05:0.50", "medium", 100),
            ("Average Precision", "(AP)", "0.05:0.50", "far", 100),
            ("Average Recall", "(AR)", "0.05:0.50", "all", 1),
            ("Average Recall", "(AR)", "0.05:0.50", "all", 10),
            ("Average Recall", "(AR)", "0.05:0.50", "all", 100),
            ("Average Recall", "(AR)", "0.05:0.50", "near", 100),
            ("Average Recall", "(AR)", "0.05:0.50", "medium", 100),
            ("Average Recall", "(AR)", "0.05:0.50", "far", 100),
        ]
        for (title, short, iou, depth, dets), value in zip(lines, self.stats):
            print(f" {title:<18} {short} @[ IoU={iou:<9} | depth={depth:>6} | maxDets={dets:>3} ] = {value:0.3f}")


def _array(name: str, value: Any) -> np.ndarray:
    try:
        return np.ascontiguousarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise TypeError(f"{name}: not an array of numbers ({e})") from None


def box3d_overlap(boxes1: Any, boxes2: Any, eps: float = 1e-4) -> Tuple[np.ndarray, np.ndarray]:
    """``pytorch3d.ops.box3d_overlap``: corners ``(N, 8, 3)`` and ``(M, 8, 3)`` in
    PyTorch3D's order, the intersection volumes and IoUs ``(N, M)``. Each box is checked
    as PyTorch3D does (faces coplanar and of non-zero area within `eps`, per face) and an
    invalid one raises ``ValueError`` naming it; the intersection is exact in float64
    (where PyTorch3D's float32 kernel errs on shared faces and far from the origin).
    Parallel over pairs; the GIL is released."""
    return _la3d.box3d_overlap(_array("boxes1", boxes1), _array("boxes2", boxes2), float(eps))


def box_to_corners(center: Any, dimensions: Any, R: Any, tolerance: float = 1e-6) -> np.ndarray:
    """Corners in Omni3D / PyTorch3D order of boxes by Omni3D's fields: ``center_cam``,
    ``dimensions`` ``[w, h, l]`` (metres) and ``R_cam`` (object axes to camera axes).
    One box ``(3,), (3,), (3, 3)`` gives ``(8, 3)``; ``N`` boxes give ``(N, 8, 3)``."""
    c, d, r = _array("center", center), _array("dimensions", dimensions), _array("R", R)
    single = c.ndim == 1
    if single:
        c, d, r = c[None], d[None], r[None]
    if c.ndim != 2 or d.ndim != 2 or r.ndim != 3:
        raise ValueError(f"center, dimensions, R: expected (N, 3), (N, 3), (N, 3, 3), got {c.shape}, {d.shape}, {r.shape}")
    out = _la3d.box_to_corners(c, d, r, float(tolerance))
    return out[0] if single else out


def corners_to_box(corners: Any, tolerance: float = 1e-3) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(center, dimensions, R)`` of boxes given by corners (``(8, 3)`` or ``(N, 8, 3)``);
    corners that are not a box within `tolerance` metres raise ``ValueError``."""
    c = _array("corners", corners)
    single = c.ndim == 2
    if single:
        c = c[None]
    if c.ndim != 3:
        raise ValueError(f"corners: expected (8, 3) or (N, 8, 3), got {c.shape}")
    center, dims, r = _la3d.corners_to_box(c, float(tolerance))
    return (center[0], dims[0], r[0]) if single else (center, dims, r)


def _points(name: str, value: Any, width: int) -> Tuple[np.ndarray, bool]:
    a = _array(name, value)
    single = a.ndim == 1
    if single:
        a = a[None]
    if a.ndim != 2 or a.shape[1] != width:
        raise ValueError(f"{name}: expected ({width},) or (N, {width}), got {a.shape}")
    return a, single


def project(K: Any, points: Any) -> np.ndarray:
    """Pixels of camera-frame points (``(3,)`` or ``(N, 3)``) by intrinsics `K` (3x3, as
    Omni3D's ``K``); NaN for a point not in front of the camera."""
    p, single = _points("points", points, 3)
    out = _la3d.project(_array("K", K), p)
    return out[0] if single else out


def unproject(K: Any, pixels: Any, depth: Any) -> np.ndarray:
    """Camera-frame points at pixels (``(2,)`` or ``(N, 2)``) and z-depths in metres."""
    p, single = _points("pixels", pixels, 2)
    z = np.atleast_1d(_array("depth", depth))
    out = _la3d.unproject(_array("K", K), p, z)
    return out[0] if single else out


def projected_boxes(K: Any, corners: Any, image_size: Optional[Tuple[int, int]] = None) -> np.ndarray:
    """XYXY 2D boxes of 3D boxes' corners (Omni3D's ``bbox2D_proj``); with
    ``image_size=(width, height)`` cut to the image (``bbox2D_trunc``). NaN rows where a
    corner is behind the camera or nothing is left in the image."""
    c = _array("corners", corners)
    single = c.ndim == 2
    if single:
        c = c[None]
    out = _la3d.projected_boxes(_array("K", K), c, None if image_size is None else (int(image_size[0]), int(image_size[1])))
    return out[0] if single else out


def read_coco3d(source: Any) -> Dict[str, Any]:
    """A COCO3D / Omni3D file (path, bytes or dict), checked field by field (a bad one
    raises ``ValueError`` naming the record and the field), as plain Python values."""
    return _la3d.read_coco3d(_source(source), "data")


def write_coco3d(data: Any, path: PathLike) -> int:
    """Checks `data` (a dict or ``COCO``) as a COCO3D file and writes it to `path`; the
    bytes written. Nothing is written when a field is wrong."""
    return _la3d.write_coco3d(_json("data", _dataset(data)), os.fspath(path), "data")


class Client(_la3d.Client):
    """A la3d coordinator: ``Client("http://host:8080", token)``; ``https://`` with the
    system's roots or ``ca_cert=PATH``, a client certificate with ``client_cert=PATH``
    (PEM of the chain and key). Calls block; errors are :class:`ApiError` (the API's
    answer: ``status``, ``code``, ``message``, ``transient``) and :class:`Unreachable`.

    Datasets: ``submit(dict)`` (the API's ``SubmitDataset``: ``name``, ``coco``,
    ``images``, ``artifacts``, ...), ``datasets()``, ``progress(id)``, ``failures(id)``,
    ``skipped(id)``, ``retry_failed(id, code=None)``, ``cancel(id)``, ``resume(id)``,
    ``export(id, path, labels="pseudo")`` (streamed to the file), ``wait(id)``.
    Review: ``open_review``, ``claim_review(id, {"annotator": ...})``, ``review_image``,
    ``change_review(id, image, {"token", "version", "change"})``, ``submit_review``,
    ``review_report``. Workers: ``workers()``.
    """

    def wait(self, dataset: int, timeout: Optional[float] = None, poll: float = 1.0) -> Dict[str, Any]:
        """Polls ``progress`` until the dataset is done or cancelled; its last progress.
        Raises ``TimeoutError`` after `timeout` seconds."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            progress = self.progress(dataset)
            if progress["state"] in ("done", "cancelled"):
                return progress
            if deadline is not None and time.monotonic() >= deadline:
                raise TimeoutError(f"dataset {dataset} is still {progress['state']} after {timeout} s")
            time.sleep(poll)

    def export_json(self, dataset: int, labels: str = "pseudo") -> Dict[str, Any]:
        """The export as a dict (whole in memory: prefer ``export`` for a large one)."""
        import tempfile

        with tempfile.TemporaryDirectory() as d:
            path = os.path.join(d, "export.json")
            self.export(dataset, path, labels)
            with open(path, "rb") as f:
                return json.load(f)
