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

import asyncio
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

    def __init__(self, spec, max_batch: int = 4, batch_wait_ms: float = 5.0):
        super().__init__(spec.name)
        self.spec = spec
        self.max_batch = max_batch
        self.batch_wait = batch_wait_ms / 1000.0
        self.network = None
        self.queue: asyncio.Queue | None = None

    def load(self) -> bool:
        self.network = load_network(self.spec.architecture, self.spec.weights, self.spec.device)
        self.ready = True
        return self.ready

    async def _batcher(self):
        """Gathers requests of one image size (and whether the field of view is known)
        for up to `batch_wait`, then runs them as one `infer()` off the event loop."""
        assert self.queue is not None
        while True:
            first = await self.queue.get()
            group = [first]
            deadline = asyncio.get_running_loop().time() + self.batch_wait
            pending = []
            while len(group) < self.max_batch:
                timeout = deadline - asyncio.get_running_loop().time()
                if timeout <= 0:
                    break
                try:
                    item = await asyncio.wait_for(self.queue.get(), timeout)
                except asyncio.TimeoutError:
                    break
                same = item[0].shape == first[0].shape and (item[1] is None) == (first[1] is None)
                (group if same else pending).append(item)
            for item in pending:
                self.queue.put_nowait(item)
            try:
                images = np.stack([g[0] for g in group])
                fovs = None if first[1] is None else [g[1] for g in group]
                tensor = torch.tensor(images / 255.0, dtype=torch.float32).permute(0, 3, 1, 2)
                tensor = tensor.to(torch.device(self.spec.device))
                out = await asyncio.to_thread(
                    infer_batch, self.network, tensor, fovs, self.spec.options, self.spec.device
                )
                for i, (_, _, future) in enumerate(group):
                    if not future.done():
                        future.set_result(({k: v[i] for k, v in out.items()}, len(group)))
            except Exception as e:  # every waiting request learns why, none hangs
                for _, _, future in group:
                    if not future.done():
                        future.set_exception(e)

    async def _run(self, rgb: np.ndarray, fov_x: float | None) -> tuple[dict[str, np.ndarray], int]:
        if self.queue is None:
            self.queue = asyncio.Queue()
            asyncio.get_running_loop().create_task(self._batcher())
        future = asyncio.get_running_loop().create_future()
        await self.queue.put((rgb, fov_x, future))
        return await future

    async def predict(self, payload: InferRequest, headers=None, response_headers=None) -> InferResponse:
        rgb = protocol.image_input(payload)
        height, width = rgb.shape[:2]
        fov_x = None
        focal = protocol.float_input(payload, "focal_px")
        if focal is not None:
            if self.spec.capability != "metric_depth" or focal.size != 1 or focal[0] <= 0:
                raise protocol.InvalidInput("input `focal_px`: one positive focal length, for metric depth")
            fov_x = math.degrees(2.0 * math.atan(width / (2.0 * float(focal[0]))))
        try:
            out, batch = await self._run(rgb, fov_x)
        except torch.OutOfMemoryError as e:
            raise protocol.model_error(self.name, f"out of memory on {self.spec.device}: {e}") from e
        except (RuntimeError, ValueError) as e:
            raise protocol.model_error(self.name, f"{type(e).__name__}: {e}") from e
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
