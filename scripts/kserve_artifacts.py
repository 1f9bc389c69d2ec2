"""A real KServe model server (PyPI `kserve` 0.21, `ModelServer`) serving la3d's scene
capabilities from a dataset's artifacts folder, so that la3d's remote backend is tested
against a real peer of the Open Inference Protocol rather than only against its own
in-test server:

- `relative`: input `image` (BYTES, a base64 PNG as la3d sends it); outputs `depth` FP32
  [H, W] (the image's `relative_depth.npy`) and `intrinsics` FP64 [3, 3] (its
  `cam_params.json` K, normalised as MoGe's);
- `metric`: input `image` and `focal_px`; output `depth` FP32 [H, W] (`metric_depth.npy`).

Which image a request is about is found from its pixels: the server decodes every image of
the dataset at start (PNG, so its decoder and la3d's agree exactly) and keys them by a
hash of the pixels. Outputs go back in the binary tensor data extension when the request
asks for it (`binary_data_output`), else as JSON.

    python scripts/kserve_artifacts.py --images DIR --artifacts DIR --port PORT
"""

import argparse
import base64
import hashlib
import io
import json
import os

import numpy as np
from PIL import Image

import kserve
from kserve import InferOutput, InferRequest, InferResponse, Model, ModelServer


def pixel_key(rgb: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(rgb).tobytes() + str(rgb.shape).encode()).hexdigest()


def decode_image(value) -> np.ndarray:
    if isinstance(value, (bytes, bytearray)):
        raw = bytes(value)
        # A BYTES element sent with content_type base64 reaches the model as text.
        try:
            raw = base64.b64decode(raw, validate=True)
        except Exception:
            pass
    else:
        raw = base64.b64decode(value)
    return np.array(Image.open(io.BytesIO(raw)).convert("RGB"))


class ArtifactsModel(Model):
    def __init__(self, name: str, index: dict, artifacts: str):
        super().__init__(name)
        self.index = index
        self.artifacts = artifacts
        self.ready = True

    def stem_of(self, payload: InferRequest) -> str:
        image = next(i for i in payload.inputs if i.name == "image")
        rgb = decode_image(image.data[0])
        stem = self.index.get(pixel_key(rgb))
        if stem is None:
            raise kserve.errors.InvalidInput("an image this server was not started with")
        return stem

    def output(self, name, array, payload, datatype="FP32"):
        dtype = np.float32 if datatype == "FP32" else np.float64
        out = InferOutput(name=name, shape=list(array.shape), datatype=datatype)
        out.set_data_from_numpy(array.astype(dtype), binary_data=payload.use_binary_outputs)
        return out

    async def predict(self, payload: InferRequest, headers=None, response_headers=None):
        stem = self.stem_of(payload)
        folder = os.path.join(self.artifacts, stem)
        if self.name == "relative":
            depth = np.load(os.path.join(folder, "relative_depth.npy"))
            with open(os.path.join(folder, "cam_params.json")) as f:
                cam = json.load(f)
            k, w, h = np.array(cam["K"], dtype=np.float64), cam["W"], cam["H"]
            k_norm = np.array(
                [[k[0, 0] / w, 0.0, (k[0, 2] + 0.5) / w], [0.0, k[1, 1] / h, (k[1, 2] + 0.5) / h], [0, 0, 1]]
            )
            outputs = [self.output("depth", depth, payload), self.output("intrinsics", k_norm, payload, "FP64")]
        else:
            depth = np.load(os.path.join(folder, "metric_depth.npy"))
            outputs = [self.output("depth", depth, payload)]
        return InferResponse(
            response_id=payload.id,
            model_name=self.name,
            infer_outputs=outputs,
            use_binary_outputs=payload.use_binary_outputs,
        )


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--images", required=True)
    parser.add_argument("--artifacts", required=True)
    parser.add_argument("--port", type=int, required=True)
    args, _ = parser.parse_known_args()
    index = {}
    for name in sorted(os.listdir(args.images)):
        rgb = np.array(Image.open(os.path.join(args.images, name)).convert("RGB"))
        index[pixel_key(rgb)] = os.path.splitext(name)[0]
    models = [ArtifactsModel(n, index, args.artifacts) for n in ("relative", "metric")]
    ModelServer(http_port=args.port, grpc_port=args.port + 1, enable_grpc=False, workers=1).start(models)


if __name__ == "__main__":
    main()
