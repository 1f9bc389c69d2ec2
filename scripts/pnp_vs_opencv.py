"""Compare la3d's PnP with OpenCV's solvePnPRansac on trials written by `la3d pnp-trials`.

OpenCV runs with the reference's settings (1000 iterations, the trial file's threshold and
confidence, SOLVEPNP_ITERATIVE, no distortion) on one thread. Success uses the same limits
as la3d's acceptance tests.
"""

import json
import sys
import time

import cv2
import numpy as np


def rotation_error_deg(r_est, r_true):
    m = r_est @ r_true.T
    sin = 0.5 * np.linalg.norm([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    cos = 0.5 * (np.trace(m) - 1.0)
    return np.degrees(np.arctan2(sin, cos))


def run(path):
    with open(path) as f:
        data = json.load(f)
    k = np.array(data["k"], dtype=np.float64)
    max_deg = data["max_rotation_error_deg"]
    max_rel = data["max_translation_error_rel"]
    ok_cv = ok_la3d = 0
    t_cv = t_la3d = 0.0
    for trial in data["trials"]:
        obj = np.array(trial["points_in_obj"], dtype=np.float64)
        img = np.array(trial["pixels"], dtype=np.float64)
        r_true = np.array(trial["truth"]["r"])
        t_true = np.array(trial["truth"]["t"])
        start = time.perf_counter()
        found, rvec, tvec, _ = cv2.solvePnPRansac(
            obj,
            img,
            k,
            None,
            iterationsCount=data["iterations"],
            reprojectionError=data["reprojection_threshold_px"],
            confidence=data["confidence"],
            flags=cv2.SOLVEPNP_ITERATIVE,
        )
        t_cv += time.perf_counter() - start
        if found:
            r_est, _ = cv2.Rodrigues(rvec)
            rel = np.linalg.norm(tvec.ravel() - t_true) / np.linalg.norm(t_true)
            if rotation_error_deg(r_est, r_true) < max_deg and rel < max_rel:
                ok_cv += 1
        t_la3d += trial["la3d_seconds"]
        r, e = trial["la3d_rotation_error_deg"], trial["la3d_translation_error_rel"]
        if r is not None and r < max_deg and e < max_rel:
            ok_la3d += 1
    n = len(data["trials"])
    return data["regime"], n, ok_la3d / n, ok_cv / n, 1e3 * t_la3d / n, 1e3 * t_cv / n


def main():
    cv2.setNumThreads(1)
    print(f"OpenCV {cv2.__version__}, one thread")
    print(f"{'regime':<10} {'trials':>6}  {'la3d ok':>8} {'OpenCV ok':>9}  {'la3d ms':>8} {'OpenCV ms':>9}")
    for path in sys.argv[1:]:
        regime, n, ok_l, ok_c, ms_l, ms_c = run(path)
        print(f"{regime:<10} {n:>6}  {100 * ok_l:>7.1f}% {100 * ok_c:>8.1f}%  {ms_l:>8.3f} {ms_c:>9.3f}")


if __name__ == "__main__":
    main()
