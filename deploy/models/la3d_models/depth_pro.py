"""Depth Pro (transformers' `DepthProForDepthEstimation`) behind la3d's `metric_depth`.

The answer is the package's own: `DepthProImageProcessor` on the RGB image, the model, then
`post_process_depth_estimation(outputs, target_sizes=[(H, W)])`. When la3d knows the focal
length (`focal_px`), it goes in as the field of view the post-processing turns back into
that focal (`fov = 2 atan(W / 2f)`), which is how Depth Pro takes a known focal; otherwise
the model's own field-of-view head gives it. Outputs `depth` FP32 [H, W] (metres) and, on
request, `focal_px` FP32 [1]. Weights: a folder written by `save_pretrained` (the model and
its `preprocessor_config.json`) or a hub id (`apple/DepthPro-hf`).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from kserve import InferRequest, InferResponse, Model

from . import protocol


def load(weights: str, device: str):
    from transformers import DepthProForDepthEstimation, DepthProImageProcessor

    processor = DepthProImageProcessor.from_pretrained(weights)
    model = DepthProForDepthEstimation.from_pretrained(weights).to(torch.device(device)).eval()
    return processor, model


def estimate(processor, model, items: list[tuple[np.ndarray, float | None]], device: str):
    """The package's call on a batch of images (any sizes: the processor resizes each to the
    model's square), a known focal put in as that image's field of view."""
    inputs = processor(images=[rgb for rgb, _ in items], return_tensors="pt").to(torch.device(device))
    with torch.inference_mode():
        outputs = model(**inputs)
        for i, (rgb, focal_px) in enumerate(items):
            if focal_px is not None:
                outputs.field_of_view[i] = math.degrees(2.0 * math.atan(0.5 * rgb.shape[1] / focal_px))
    sizes = [rgb.shape[:2] for rgb, _ in items]
    answers = []
    for post in processor.post_process_depth_estimation(outputs, target_sizes=sizes):
        focal = post["focal_length"]
        answers.append((post["predicted_depth"].detach().float().cpu().numpy(),
                        None if focal is None else float(focal)))
    return answers


class DepthProServed(Model):
    def __init__(self, spec):
        super().__init__(spec.name)
        self.spec = spec
        self.processor = None
        self.model = None
        self.batcher = protocol.Batcher(spec.name, spec.device, self._estimate, spec.options)

    def load(self) -> bool:
        self.processor, self.model = load(self.spec.weights, self.spec.device)
        if not self.model.config.use_fov_model:
            raise ValueError("this Depth Pro has no field-of-view head (use_fov_model = false)")
        self.ready = True
        return self.ready

    def _estimate(self, items):
        return estimate(self.processor, self.model, items, self.spec.device)

    async def predict(self, payload: InferRequest, headers=None, response_headers=None) -> InferResponse:
        rgb = protocol.image_input(payload)
        focal = protocol.float_input(payload, "focal_px")
        if focal is not None and (focal.size != 1 or focal[0] <= 0):
            raise protocol.InvalidInput("input `focal_px`: one positive focal length, pixels")
        known = None if focal is None else float(focal[0])
        (depth, focal_px), batch = await self.batcher.submit(None, (rgb, known))
        if not np.isfinite(depth).any() or focal_px is None or not math.isfinite(focal_px):
            raise protocol.model_error(self.name, "the depth or the focal came out NaN (are the weights right?)")
        names = protocol.requested(payload, ("depth",), ("depth", "focal_px"))
        values = {"depth": depth.astype(np.float32), "focal_px": np.array([focal_px], dtype=np.float32)}
        outputs = [protocol.tensor_output(n, values[n], payload) for n in names]
        return protocol.respond(self.name, payload, outputs, {"batch_size": batch})
