"""The Python package's benchmark: `la3d.evaluate` on the evaluation benchmark's data
(5,400 ground-truth boxes, 54,000 predictions) against pycocotools' COCOeval with an exact
3D IoU in Python (scipy), in one run, and `la3d.box3d_overlap`'s pairs per second against
the same scipy IoU. Run by scripts/bench-python; prints a table."""

import json
import pathlib
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "scripts"))
from eval_vs_pycocotools import overlap3d, reference_eval  # noqa: E402

import la3d  # noqa: E402


def timed(f, repeat=1):
    best = None
    for _ in range(repeat):
        start = time.perf_counter()
        out = f()
        took = time.perf_counter() - start
        best = took if best is None else min(best, took)
    return best, out


def random_boxes(rng, n, spread):
    centers = rng.uniform(-spread, spread, size=(n, 3)) + [0, 0, 10]
    dims = rng.uniform(0.3, 3.0, size=(n, 3))
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    r = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], 1)
    return la3d.box_to_corners(centers, dims, r)


def main():
    data = pathlib.Path(sys.argv[1])
    gt_path, pred_path = data / "gt.json", data / "pred.json"
    rows = []
    files_s, ours = timed(lambda: la3d.evaluate(gt_path, pred_path), repeat=3)
    gt, preds = json.loads(gt_path.read_text()), json.loads(pred_path.read_text())
    dicts_s, _ = timed(lambda: la3d.evaluate(gt, preds), repeat=3)
    py_s, py_ap, iou_s = reference_eval(gt, preds)
    rows.append(("evaluate, files (paths; parsing included)", f"{files_s:.3f} s", f"AP3D {ours['AP']:.4f}"))
    rows.append(("evaluate, parsed dicts (read directly, no JSON between)", f"{dicts_s:.3f} s", ""))
    rows.append(("pycocotools COCOeval + scipy exact 3D IoU (evaluate + accumulate only)", f"{py_s:.2f} s",
                 f"AP3D {py_ap:.4f} (IoU {iou_s:.2f} s)"))
    rows.append(("ratio, files / parsed dicts", f"{py_s / files_s:.0f}x / {py_s / dicts_s:.0f}x", "goal >= 100x"))

    seed = 7
    rng = np.random.default_rng(seed)
    near_a, near_b = random_boxes(rng, 1000, 1.0), random_boxes(rng, 1000, 1.0)
    far_a, far_b = random_boxes(rng, 1000, 30.0), random_boxes(rng, 1000, 30.0)
    near_s, (vol, _) = timed(lambda: la3d.box3d_overlap(near_a, near_b), repeat=3)
    far_s, _ = timed(lambda: la3d.box3d_overlap(far_a, far_b), repeat=3)
    k = 200
    ref_s, _ = timed(lambda: [overlap3d(near_a[i], near_b[i]) for i in range(k)])
    met = float((vol > 0).mean())
    rows.append((f"box3d_overlap 1000 x 1000, {100 * met:.0f} % of pairs overlapping (seed {seed})",
                 f"{1e6 / near_s:,.0f} pairs/s", f"{near_s:.3f} s"))
    rows.append(("box3d_overlap 1000 x 1000, boxes spread over 60 m (most pairs apart)",
                 f"{1e6 / far_s:,.0f} pairs/s", f"{far_s:.3f} s"))
    rows.append(("scipy half-space intersection, overlapping pairs", f"{k / ref_s:,.0f} pairs/s", ""))
    width = max(len(r[0]) for r in rows)
    print(f"{len(gt['annotations'])} ground truth, {len(preds)} predictions; best of 3 runs for la3d")
    for name, value, note in rows:
        print(f"{name:<{width}}  {value:>18}  {note}")


if __name__ == "__main__":
    main()
