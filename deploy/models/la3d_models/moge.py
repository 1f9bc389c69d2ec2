"""MoGe (PyPI `dlr-moge`) behind la3d's `relative_geometry` and `metric_depth` capabilities.

The answer is MoGe's own `infer()` on the image as MoGe's scripts feed it (RGB / 255,
[3, H, W] float32), nothing post-processed here:

- `relative_geometry`: `depth` FP32 [H, W] (MoGe-2's is already metric, MoGe-1's true up
  to scale) and `intrinsics` FP32 [3, 3] (normalised by the image's size, principal
  point 0.5); on request (`outputs` in the body) also `points` FP32 [H, W, 3], `mask`
  BOOL [H, W] and, for MoGe-2, `normal` FP32 [H, W, 3]. Pixels `infer()` masks out are
  NaN (null in JSON), which la3d reads as invalid.
- `metric_depth` (MoGe-2): `depth` in metres; with `focal_px` in the request the known
  horizontal field of view goes to `infer(fov_x=...)`, so only the shift is solved.

Options (`[models.options]`): `resolution_level` (0-9, MoGe's default 9) or `num_tokens`
(fixes the ViT's token count), `use_fp16` (default: on CUDA only). Concurrent requests
for images of one size are run as one batch (`max_batch`, within `batch_wait_ms`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from kserve import InferRequest, InferResponse, Model

from . import protocol

RELATIVE_OUTPUTS = ("depth", "intrinsics", "points", "mask", "normal")


def load_network(architecture: str, weights: str, device: str) -> torch.nn.Module:
    """The network as MoGe's own loader reads a checkpoint (a local file or a hub id)."""
    if architecture == "moge-1":
        from moge.model.v1 import MoGeModel
    else:
        from moge.model.v2 import MoGeModel
    model = MoGeModel.from_pretrained(weights)
    return model.to(torch.device(device)).eval()


def infer_batch(network, images: torch.Tensor, fov_x: list[float] | None, options: dict[str, Any], device: str):
    kwargs = {
        "use_fp16": bool(options.get("use_fp16", device.startswith("cuda"))),
        "resolution_level": int(options.get("resolution_level", 9)),
    }
    if "num_tokens" in options:
        kwargs["num_tokens"] = int(options["num_tokens"])
    if fov_x is not None:
        kwargs["fov_x"] = torch.tensor(fov_x, dtype=torch.float32, device=images.device)
    with torch.inference_mode():
        out = network.infer(images, **kwargs)
    return {k: v.detach().cpu().numpy() for k, v in out.items()}


class MoGeServed(Model):
    """One MoGe network under one name, serving one capability."""

    def __init__(self, spec):
        super().__init__(spec.name)
        self.spec = spec
        self.network = None
        self.batcher = protocol.Batcher(spec.name, spec.device, self._infer, spec.options)

    def load(self) -> bool:
        self.network = load_network(self.spec.architecture, self.spec.weights, self.spec.device)
        self.ready = True
        return self.ready

    def _infer(self, items: list[tuple[np.ndarray, float | None]]) -> list[dict[str, np.ndarray]]:
        """One `infer()` on images of one size (all with a known field of view, or none)."""
        images = np.stack([rgb for rgb, _ in items])
        fovs = None if items[0][1] is None else [fov for _, fov in items]
        tensor = torch.tensor(images / 255.0, dtype=torch.float32).permute(0, 3, 1, 2)
        tensor = tensor.to(torch.device(self.spec.device))
        out = infer_batch(self.network, tensor, fovs, self.spec.options, self.spec.device)
        return [{k: v[i] for k, v in out.items()} for i in range(len(items))]

    async def predict(self, payload: InferRequest, headers=None, response_headers=None) -> InferResponse:
        rgb = protocol.image_input(payload)
        height, width = rgb.shape[:2]
        fov_x = None
        focal = protocol.float_input(payload, "focal_px")
        if focal is not None:
            if self.spec.capability != "metric_depth" or focal.size != 1 or focal[0] <= 0:
                raise protocol.InvalidInput("input `focal_px`: one positive focal length, for metric depth")
            fov_x = math.degrees(2.0 * math.atan(width / (2.0 * float(focal[0]))))
        out, batch = await self.batcher.submit((rgb.shape, fov_x is None), (rgb, fov_x))
        if self.spec.capability == "metric_depth":
            names = protocol.requested(payload, ("depth",), ("depth",))
        else:
            available = tuple(n for n in RELATIVE_OUTPUTS if n in out)
            names = protocol.requested(payload, ("depth", "intrinsics"), available)
        depth = out["depth"]
        finite = np.isfinite(depth)
        if not finite.any():
            raise protocol.model_error(
                self.name, "no valid depth: every pixel is masked out or NaN (are the weights right?)"
            )
        if np.isnan(out["intrinsics"]).any():
            raise protocol.model_error(self.name, "the intrinsics came out NaN (are the weights right?)")
        outputs = []
        for name in names:
            value = out[name]
            if name in ("depth", "points"):
                value = np.where(np.isfinite(value), value, np.nan).astype(np.float32)
            outputs.append(protocol.tensor_output(name, value, payload))
        # How many requests ran in this one's batch: what a benchmark of the batcher reads.
        return protocol.respond(self.name, payload, outputs, {"batch_size": batch})
