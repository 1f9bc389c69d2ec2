"""pycocotools' COCOeval with a 3D IoU, set up as Omni3D's evaluator: IoU thresholds 0.05
to 0.50, depth ranges instead of area ranges, Omni3D's ground-truth ignore rules. Prints
its time beside la3d's (the whole `la3d eval` command, file parsing included) and the AP3D
both report."""

import contextlib
import io
import json
import sys
import time
from collections import defaultdict

import numpy as np
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection

FACES = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [3, 7, 6, 2], [0, 4, 7, 3], [1, 2, 6, 5]]


def halfspaces(c):
    center = c.mean(0)
    rows = []
    for f in FACES:
        p = c[f]
        n = sum(np.cross(p[i], p[(i + 1) % 4]) for i in range(4))
        n /= np.linalg.norm(n)
        off = (p @ n).mean()
        if n @ center > off:
            n, off = -n, -off
        rows.append(np.r_[n, -off])
    return np.array(rows)


def overlap3d(a, b):
    """Intersection volume and IoU of two boxes' corners: the Chebyshev centre by a linear
    program, the intersection of the 12 half-spaces about it, its hull's volume."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if np.linalg.norm(a.mean(0) - b.mean(0)) > np.linalg.norm(a - a.mean(0), axis=1).max() + np.linalg.norm(b - b.mean(0), axis=1).max():
        return 0.0, 0.0
    origin = a.mean(0)
    a, b = a - origin, b - origin
    hs = np.vstack([halfspaces(a), halfspaces(b)])
    normals, offsets = hs[:, :3], -hs[:, 3]
    res = linprog(np.r_[0, 0, 0, -1], A_ub=np.c_[normals, np.linalg.norm(normals, axis=1)], b_ub=offsets,
                  bounds=[(None, None)] * 3 + [(0, None)])
    if res.status != 0 or res.x[3] < 1e-9:
        return 0.0, 0.0
    inter = ConvexHull(HalfspaceIntersection(hs, res.x[:3]).intersections).volume
    va, vb = ConvexHull(a).volume, ConvexHull(b).volume
    return inter, inter / (va + vb - inter)


def iou3d(a, b):
    return overlap3d(a, b)[1]


def is_ignore(a, image_h):
    if a["behind_camera"] or not a["valid3D"]:
        return True
    ig = any(d <= 0 for d in a["dimensions"]) or a["center_cam"][2] > 1e8
    ig |= a["lidar_pts"] == 0 or a["segmentation_pts"] == 0 or a["depth_error"] > 0.5
    # Omni3D's is_ignore with TRUNC_2D_BOXES (configs/Base.yaml): the projected box cut
    # to the image when the file has it, else the projected one.
    b = a.get("bbox2D_trunc")
    if b is None or all(v == -1 for v in b):
        b = a["bbox2D_proj"]
    h = b[3] - b[1]
    ig |= h <= 0.0625 * image_h or h >= 1.5 * image_h
    ig |= a["truncation"] >= 0 and a["truncation"] >= 1 / 3
    ig |= a["visibility"] >= 0 and a["visibility"] <= 1 / 3
    return bool(ig)


class Omni3DStyleEval(COCOeval):
    def _prepare(self):
        p = self.params
        gts = self.cocoGt.loadAnns(self.cocoGt.getAnnIds(imgIds=p.imgIds, catIds=p.catIds))
        dts = self.cocoDt.loadAnns(self.cocoDt.getAnnIds(imgIds=p.imgIds, catIds=p.catIds))
        self._gts, self._dts = defaultdict(list), defaultdict(list)
        for g in gts:
            self._gts[g["image_id"], g["category_id"]].append(g)
        for d in dts:
            self._dts[d["image_id"], d["category_id"]].append(d)
        self.evalImgs = defaultdict(list)
        self.eval = {}

    iou_seconds = 0.0

    def computeIoU(self, imgId, catId):
        start = time.perf_counter()
        try:
            return self._compute_iou(imgId, catId)
        finally:
            Omni3DStyleEval.iou_seconds += time.perf_counter() - start

    def _compute_iou(self, imgId, catId):
        gt, dt = self._gts[imgId, catId], self._dts[imgId, catId]
        if len(gt) == 0 and len(dt) == 0:
            return []
        inds = np.argsort([-d["score"] for d in dt], kind="mergesort")
        dt = [dt[i] for i in inds][: self.params.maxDets[-1]]
        if not dt or not gt:
            return []
        return np.array([[iou3d(d["bbox3D"], g["bbox3D_cam"]) for g in gt] for d in dt])


def reference_eval(gt, preds):
    """Runs the evaluation on parsed files (changed in place); its seconds (COCOeval's
    evaluate and accumulate), the AP3D, and the seconds of those spent in the 3D IoU."""
    Omni3DStyleEval.iou_seconds = 0.0
    heights = {i["id"]: i["height"] for i in gt["images"]}
    for a in gt["annotations"]:
        a["ignore"] = is_ignore(a, heights[a["image_id"]])
        a["iscrowd"] = 0
        a["area"] = a["center_cam"][2]  # the range variable is depth
        a["bbox"] = [a["bbox2D_proj"][0], a["bbox2D_proj"][1], a["bbox2D_proj"][2] - a["bbox2D_proj"][0], a["bbox2D_proj"][3] - a["bbox2D_proj"][1]]
    for i, d in enumerate(preds):
        d["id"] = i + 1
        d["area"] = d["depth"]
        d["iscrowd"] = 0
    with contextlib.redirect_stdout(io.StringIO()):
        coco_gt = COCO()
        coco_gt.dataset = gt
        coco_gt.createIndex()
        coco_dt = COCO()
        coco_dt.dataset = {"images": gt["images"], "categories": gt["categories"], "annotations": preds}
        coco_dt.createIndex()
        ev = Omni3DStyleEval(coco_gt, coco_dt, "bbox")
        ev.params.iouThrs = np.linspace(0.05, 0.5, 10)
        ev.params.areaRng = [[0, 1e5], [0, 10], [10, 35], [35, 1e5]]
        ev.params.areaRngLbl = ["all", "near", "medium", "far"]
        start = time.perf_counter()
        ev.evaluate()
        ev.accumulate()
        py_s = time.perf_counter() - start
    p = ev.eval["precision"][:, :, :, 0, 2]
    return py_s, 100 * p[p > -1].mean(), Omni3DStyleEval.iou_seconds


def main():
    gt_path, pred_path, la3d_json, la3d_s = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
    gt = json.load(open(gt_path))
    preds = json.load(open(pred_path))
    py_s, ap, iou_s = reference_eval(gt, preds)
    la3d_ap = json.load(open(la3d_json))["summary"]["AP"]
    print(f"{len(gt['annotations'])} ground truth, {len(preds)} predictions")
    print(f"pycocotools COCOeval + 3D IoU: {py_s:8.2f} s   AP3D {ap:.4f}"
          f"   (of which the scipy 3D IoU {iou_s:.2f} s, matching and accumulation {py_s - iou_s:.2f} s)")
    print(f"la3d eval (whole command):     {la3d_s:8.2f} s   AP3D {la3d_ap:.4f}")
    print(f"ratio: la3d is {py_s / la3d_s:.0f}x faster")


if __name__ == "__main__":
    main()
