"""OWLv2 (transformers `Owlv2ForObjectDetection`) behind la3d's `detection` capability:
boxes of named categories in a photo, for photos with no annotations at all.

The answer is transformers' own: the processor on the image and the names (each as
OWLv2's documented query, "a photo of a NAME"), the model, then the processor's
`post_process_grounded_object_detection` at `threshold`. OWLv2 pads a photo to a square
at the bottom and right before resizing, so its boxes are read against the padded
square's size (both sides the photo's longer one), which leaves them in the photo's own
pixels. Inputs `image` (PNG) and `categories` BYTES [K]; outputs `boxes` FP32 [N, 4]
(x0, y0, x1, y1, pixels), `scores` FP32 [N], `labels` FP32 [N] (indices into
`categories`). Architecture `owlv2`; weights a folder written by `save_pretrained` or a
hub id (`google/owlv2-base-patch16-ensemble`). Options `threshold` (0.1),
`max_detections` (100, the highest scores kept).
"""

from __future__ import annotations

import numpy as np
import torch
from PIL import Image

from kserve import InferRequest, InferResponse, Model

from . import protocol

MAX_CATEGORIES = 100


def load_detector(weights: str, device: str):
    from transformers import Owlv2ForObjectDetection, Owlv2Processor

    processor = Owlv2Processor.from_pretrained(weights)
    model = Owlv2ForObjectDetection.from_pretrained(weights).to(torch.device(device)).eval()
    return processor, model


def queries(names: list[str]) -> list[str]:
    return [f"a photo of a {name}" for name in names]


def detect(processor, model, images: list[np.ndarray], names: list[str], threshold: float, limit: int):
    """The package's call on a batch of photos (any sizes: each is padded to a square and
    resized) asked for the same names; per photo its boxes, scores and labels."""
    photos = [Image.fromarray(rgb) for rgb in images]
    inputs = processor(text=[queries(names)] * len(photos), images=photos, return_tensors="pt").to(model.device)
    with torch.inference_mode():
        outputs = model(**inputs)
    sides = torch.tensor([[max(p.size), max(p.size)] for p in photos])
    answers = []
    for found in processor.post_process_grounded_object_detection(
            outputs=outputs, threshold=threshold, target_sizes=sides):
        boxes = found["boxes"].cpu().numpy().astype(np.float32).reshape(-1, 4)
        scores = found["scores"].cpu().numpy().astype(np.float32)
        labels = found["labels"].cpu().numpy().astype(np.float32)
        keep = np.argsort(-scores, kind="stable")[:limit]
        answers.append((boxes[keep], scores[keep], labels[keep]))
    return answers


class Owlv2Served(Model):
    def __init__(self, spec):
        super().__init__(spec.name)
        self.spec = spec
        self.threshold = float(spec.options.get("threshold", 0.1))
        self.limit = int(spec.options.get("max_detections", 100))
        self.processor = self.model = None
        self.batcher = protocol.Batcher(spec.name, spec.device, self._detect, spec.options)

    def load(self) -> bool:
        self.processor, self.model = load_detector(self.spec.weights, self.spec.device)
        self.ready = True
        return self.ready

    def _detect(self, items):
        return detect(self.processor, self.model, [rgb for rgb, _ in items], items[0][1], self.threshold,
                      self.limit)

    async def predict(self, payload: InferRequest, headers=None, response_headers=None) -> InferResponse:
        rgb = protocol.image_input(payload)
        tensor = protocol.find_input(payload, "categories")
        if tensor is None or not tensor.data or len(tensor.data) > MAX_CATEGORIES:
            raise protocol.InvalidInput(f"input `categories`: BYTES [K], 1 to {MAX_CATEGORIES} names")
        names = [v if isinstance(v, str) else bytes(v).decode("utf-8", "replace") for v in tensor.data]
        if any(not n.strip() or len(n) > 200 or "\0" in n for n in names):
            raise protocol.InvalidInput("input `categories`: each name 1 to 200 characters, no NUL")
        # Photos asked for the same names run as one batch.
        (boxes, scores, labels), batch = await self.batcher.submit(tuple(names), (rgb, names))
        if not (np.all(np.isfinite(boxes)) and np.all(np.isfinite(scores))):
            raise protocol.model_error(self.name, "the boxes came out NaN (are the weights right?)")
        outputs = [protocol.tensor_output(n, a, payload)
                   for n, a in (("boxes", boxes), ("scores", scores), ("labels", labels))]
        return protocol.respond(self.name, payload, outputs, {"batch_size": batch})
