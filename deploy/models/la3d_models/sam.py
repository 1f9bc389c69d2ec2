"""SAM (PyPI `segment-anything`) behind la3d's `segmentation` capability: masks from boxes.

The answer is `SamPredictor`'s own: `set_image` on the RGB image, then `predict(box=...,
multimask_output=False)` for each box, SAM's documented call for a box prompt. Inputs
`image` (PNG) and `boxes` FP32 [N, 4] (x0, y0, x1, y1, pixels); outputs `masks` BOOL
[N, H, W] and `scores` FP32 [N] (SAM's predicted IoU). Architectures `sam-vit-b`,
`sam-vit-l`, `sam-vit-h`; weights a local checkpoint (SAM's `.pth`). One image at a time
per model (the predictor holds the image's embedding).
"""

from __future__ import annotations

import asyncio

import numpy as np
import torch

from kserve import InferRequest, InferResponse, Model

from . import protocol

REGISTRY = {"sam-vit-b": "vit_b", "sam-vit-l": "vit_l", "sam-vit-h": "vit_h"}
MAX_BOXES = 256


def load_predictor(architecture: str, weights: str, device: str):
    from segment_anything import SamPredictor, sam_model_registry

    sam = sam_model_registry[REGISTRY[architecture]](checkpoint=weights)
    return SamPredictor(sam.to(torch.device(device)).eval())


def masks_for(predictor, rgb: np.ndarray, boxes: np.ndarray):
    predictor.set_image(rgb)
    masks, scores = [], []
    for box in boxes:
        m, s, _ = predictor.predict(box=box, multimask_output=False)
        masks.append(m[0])
        scores.append(float(s[0]))
    return np.stack(masks).astype(bool), np.array(scores, dtype=np.float32)


class SamServed(Model):
    def __init__(self, spec):
        super().__init__(spec.name)
        self.spec = spec
        self.predictor = None
        self.lock = asyncio.Lock()

    def load(self) -> bool:
        self.predictor = load_predictor(self.spec.architecture, self.spec.weights, self.spec.device)
        self.ready = True
        return self.ready

    async def predict(self, payload: InferRequest, headers=None, response_headers=None) -> InferResponse:
        rgb = protocol.image_input(payload)
        boxes = protocol.float_input(payload, "boxes")
        if boxes is None or boxes.size % 4 != 0 or not 1 <= boxes.size // 4 <= MAX_BOXES:
            raise protocol.InvalidInput(f"input `boxes`: FP32 [N, 4] with 1 to {MAX_BOXES} boxes")
        boxes = boxes.reshape(-1, 4)
        if np.any(boxes[:, 2] < boxes[:, 0]) or np.any(boxes[:, 3] < boxes[:, 1]):
            raise protocol.InvalidInput("input `boxes`: each box is x0, y0, x1, y1 with x1 >= x0, y1 >= y0")
        masks, scores = await protocol.run_model(self.name, self.spec.device, self.lock, masks_for, self.predictor,
                                                 rgb, boxes)
        if not np.all(np.isfinite(scores)):
            raise protocol.model_error(self.name, "the scores came out NaN (are the weights right?)")
        outputs = [protocol.tensor_output("masks", masks, payload), protocol.tensor_output("scores", scores, payload)]
        return protocol.respond(self.name, payload, outputs)
