"""SAM (PyPI `segment-anything`) behind la3d's `segmentation` capability: masks from boxes.

The answer is `SamPredictor`'s own: `set_image` on the RGB image, then `predict(box=...,
multimask_output=False)` for each box, SAM's documented call for a box prompt. Inputs
`image` (PNG) and `boxes` FP32 [N, 4] (x0, y0, x1, y1, pixels); outputs `masks` BOOL
[N, H, W] and `scores` FP32 [N] (SAM's predicted IoU). Architectures `sam-vit-b`,
`sam-vit-l`, `sam-vit-h`; weights a local checkpoint (SAM's `.pth`). One image at a time
Concurrent requests are batched: their images go through SAM's image encoder as one
batch (each resized and padded as `set_image` does, to the encoder's square), then each
image's boxes through `predict` on its own embedding.
"""

from __future__ import annotations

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


def embed(predictor, images: list[np.ndarray]) -> tuple[torch.Tensor, list[tuple[int, ...]]]:
    """`set_image`'s embedding for each image, the encoder run once on the batch."""
    model = predictor.model
    prepared = []
    for rgb in images:
        if model.image_format != "RGB":
            rgb = rgb[..., ::-1]
        resized = torch.as_tensor(predictor.transform.apply_image(rgb), device=predictor.device)
        prepared.append(resized.permute(2, 0, 1).contiguous()[None])
    with torch.no_grad():
        features = model.image_encoder(torch.cat([model.preprocess(t) for t in prepared]))
    return features, [tuple(t.shape[-2:]) for t in prepared]


def masks_for(predictor, items: list[tuple[np.ndarray, np.ndarray]]):
    """What `set_image` then `predict(box=...)` per box gives, for each (image, boxes)."""
    features, input_sizes = embed(predictor, [rgb for rgb, _ in items])
    answers = []
    for i, (rgb, boxes) in enumerate(items):
        # The state `set_torch_image` leaves, with this image's row of the batch's embedding.
        predictor.reset_image()
        predictor.original_size = rgb.shape[:2]
        predictor.input_size = input_sizes[i]
        predictor.features = features[i : i + 1]
        predictor.is_image_set = True
        masks, scores = [], []
        for box in boxes:
            m, s, _ = predictor.predict(box=box, multimask_output=False)
            masks.append(m[0])
            scores.append(float(s[0]))
        answers.append((np.stack(masks).astype(bool), np.array(scores, dtype=np.float32)))
    predictor.reset_image()
    return answers


class SamServed(Model):
    def __init__(self, spec):
        super().__init__(spec.name)
        self.spec = spec
        self.predictor = None
        self.batcher = protocol.Batcher(spec.name, spec.device, self._masks, spec.options)

    def load(self) -> bool:
        self.predictor = load_predictor(self.spec.architecture, self.spec.weights, self.spec.device)
        self.ready = True
        return self.ready

    def _masks(self, items):
        return masks_for(self.predictor, items)

    async def predict(self, payload: InferRequest, headers=None, response_headers=None) -> InferResponse:
        rgb = protocol.image_input(payload)
        boxes = protocol.float_input(payload, "boxes")
        if boxes is None or boxes.size % 4 != 0 or not 1 <= boxes.size // 4 <= MAX_BOXES:
            raise protocol.InvalidInput(f"input `boxes`: FP32 [N, 4] with 1 to {MAX_BOXES} boxes")
        boxes = boxes.reshape(-1, 4)
        if np.any(boxes[:, 2] < boxes[:, 0]) or np.any(boxes[:, 3] < boxes[:, 1]):
            raise protocol.InvalidInput("input `boxes`: each box is x0, y0, x1, y1 with x1 >= x0, y1 >= y0")
        (masks, scores), batch = await self.batcher.submit(None, (rgb, boxes))
        if not np.all(np.isfinite(scores)):
            raise protocol.model_error(self.name, "the scores came out NaN (are the weights right?)")
        outputs = [protocol.tensor_output("masks", masks, payload), protocol.tensor_output("scores", scores, payload)]
        return protocol.respond(self.name, payload, outputs, {"batch_size": batch})
