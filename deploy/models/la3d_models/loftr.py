"""LoFTR (PyPI `kornia`) behind la3d's `matcher` capability: dense matches between the
object's crop and a rendered view of its mesh.

The paper matches with MASt3R, which is not packaged; LoFTR is the packaged dense matcher
whose answer is already what the paper asks of MASt3R's: its coarse stage keeps only
mutual (reciprocal) nearest neighbours of the dual-softmax confidence above `threshold`,
then refines each to sub-pixel. The answer is kornia's own `LoFTR` call on the two images
in grey, [0, 1], as its documentation gives: inputs `query` and `reference` (PNG), output
`matches` FP32 [N, 4] (query u, v, reference u, v, pixels) and `confidence` FP32 [N].

Architecture `loftr`; weights a local checkpoint in the layout kornia's pretrained files
have (`{"state_dict": ...}`, LoFTR's own `.ckpt`) or one of kornia's names (`outdoor`,
`indoor`, `indoor_new`), read through kornia's loader. Options: `threshold` (coarse
confidence, kornia's default 0.2); `max_side` (pixels, none by default): a larger image is
shrunk (area average) to fit before matching and its matches scaled back to its pixels,
as LoFTR's own demos run at 640-840 px.
"""

from __future__ import annotations

import asyncio
import copy

import numpy as np
import torch
from PIL import Image

from kserve import InferRequest, InferResponse, Model

from . import protocol

KORNIA_NAMES = ("outdoor", "indoor", "indoor_new")


def load_matcher(weights: str, device: str, threshold: float | None = None):
    import kornia.feature as KF

    config = copy.deepcopy(KF.loftr.loftr.default_cfg)
    if threshold is not None:
        config["match_coarse"]["thr"] = float(threshold)
    if weights in KORNIA_NAMES:
        model = KF.LoFTR(pretrained=weights, config=config)
    else:
        model = KF.LoFTR(pretrained=None, config=config)
        state = torch.load(weights, map_location="cpu", weights_only=True)
        model.load_state_dict(state["state_dict"] if "state_dict" in state else state)
    return model.to(torch.device(device)).eval()


def grey(rgb: np.ndarray, device) -> torch.Tensor:
    import kornia

    t = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].float() / 255.0
    return kornia.color.rgb_to_grayscale(t).to(device)


def fitted(rgb: np.ndarray, max_side: int | None):
    """The image shrunk to fit `max_side` (area average), and the factor back to its pixels."""
    h, w = rgb.shape[:2]
    if max_side is None or max(h, w) <= max_side:
        return rgb, 1.0
    scale = max_side / max(h, w)
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return np.asarray(Image.fromarray(rgb).resize(size, Image.BOX)), w / size[0]


def match(model, query: np.ndarray, reference: np.ndarray, max_side: int | None = None):
    device = next(model.parameters()).device
    (q, q_back), (r, r_back) = fitted(query, max_side), fitted(reference, max_side)
    with torch.inference_mode():
        out = model({"image0": grey(q, device), "image1": grey(r, device)})
    k0, k1 = out["keypoints0"].cpu().numpy() * q_back, out["keypoints1"].cpu().numpy() * r_back
    return np.concatenate([k0, k1], axis=1).astype(np.float32).reshape(-1, 4), out["confidence"].cpu().numpy()


class LoftrServed(Model):
    def __init__(self, spec):
        super().__init__(spec.name)
        self.spec = spec
        self.model = None
        self.lock = asyncio.Lock()

    def load(self) -> bool:
        self.model = load_matcher(self.spec.weights, self.spec.device, self.spec.options.get("threshold"))
        self.ready = True
        return self.ready

    async def predict(self, payload: InferRequest, headers=None, response_headers=None) -> InferResponse:
        query = protocol.image_input(payload, "query")
        reference = protocol.image_input(payload, "reference")
        names = protocol.requested(payload, ("matches", "confidence"), ("matches", "confidence"))
        matches, confidence = await protocol.run_model(self.name, self.spec.device, self.lock, match, self.model,
                                                       query, reference, self.spec.options.get("max_side"))
        if not np.all(np.isfinite(matches)):
            raise protocol.model_error(self.name, "the matches came out NaN (are the weights right?)")
        tensors = {"matches": matches, "confidence": confidence}
        outputs = [protocol.tensor_output(n, tensors[n], payload) for n in names]
        return protocol.respond(self.name, payload, outputs)
