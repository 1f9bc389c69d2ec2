"""Loads a `la3d synth` dataset with pycocotools and checks every mask: it decodes, and
its area and box are the ones la3d wrote. Exits non-zero on any difference.

    python scripts/check_synth_with_pycocotools.py DATASET_DIR
"""

import contextlib
import io
import os
import sys

from pycocotools import mask as mask_utils
from pycocotools.coco import COCO


def main():
    root = sys.argv[1]
    with contextlib.redirect_stdout(io.StringIO()):
        coco = COCO(os.path.join(root, "instances.json"))
    bad = 0
    for ann in coco.loadAnns(coco.getAnnIds()):
        rle = coco.annToRLE(ann)
        m = coco.annToMask(ann)
        area = int(mask_utils.area(rle))
        box = [float(v) for v in mask_utils.toBbox(rle)]
        if area != int(m.sum()) or area != ann["area"] or box != ann["bbox"]:
            bad += 1
            print(f"annotation {ann['id']}: pycocotools area {area} box {box}, file area {ann['area']} box {ann['bbox']}")
    n = len(coco.getAnnIds())
    print(f"pycocotools: {len(coco.getImgIds())} images, {n} annotations, {n - bad} passed, {bad} failed")
    sys.exit(1 if bad or n == 0 else 0)


if __name__ == "__main__":
    main()
