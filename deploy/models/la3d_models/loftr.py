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


def match(model, pairs: list[tuple[np.ndarray, np.ndarray]], max_side: int | None = None):
    """kornia's call on a batch of pairs (every query of one size, every reference of one
    size, once fitted), the matches split back by kornia's `batch_indexes`."""
    device = next(model.parameters()).device
    fits = [(fitted(q, max_side), fitted(r, max_side)) for q, r in pairs]
    image0 = torch.cat([grey(q, device) for (q, _), _ in fits])
    image1 = torch.cat([grey(r, device) for _, (r, _) in fits])
    with torch.inference_mode():
        out = model({"image0": image0, "image1": image1})
    which = out["batch_indexes"].cpu().numpy()
    k0, k1 = out["keypoints0"].cpu().numpy(), out["keypoints1"].cpu().numpy()
    confidence = out["confidence"].cpu().numpy()
    answers = []
    for i, ((_, q_back), (_, r_back)) in enumerate(fits):
        rows = which == i
        matches = np.concatenate([k0[rows] * q_back, k1[rows] * r_back], axis=1)
        answers.append((matches.astype(np.float32).reshape(-1, 4), confidence[rows]))
    return answers


class LoftrServed(Model):
    def __init__(self, spec):
        super().__init__(spec.name)
        self.spec = spec
        self.model = None
        self.batcher = protocol.Batcher(spec.name, spec.device, self._match, spec.options)

    def load(self) -> bool:
        self.model = load_matcher(self.spec.weights, self.spec.device, self.spec.options.get("threshold"))
        self.ready = True
        return self.ready

    def _match(self, items):
        return match(self.model, items, self.spec.options.get("max_side"))

    async def predict(self, payload: InferRequest, headers=None, response_headers=None) -> InferResponse:
        query = protocol.image_input(payload, "query")
        reference = protocol.image_input(payload, "reference")
        names = protocol.requested(payload, ("matches", "confidence"), ("matches", "confidence"))
        max_side = self.spec.options.get("max_side")
        shapes = (fitted(query, max_side)[0].shape, fitted(reference, max_side)[0].shape)
        (matches, confidence), batch = await self.batcher.submit(shapes, (query, reference))
        if not np.all(np.isfinite(matches)):
            raise protocol.model_error(self.name, "the matches came out NaN (are the weights right?)")
        tensors = {"matches": matches, "confidence": confidence}
        outputs = [protocol.tensor_output(n, tensors[n], payload) for n in names]
        return protocol.respond(self.name, payload, outputs, {"batch_size": batch})
