"""A real KServe model server (PyPI `kserve` 0.21, `ModelServer`) serving every one of
la3d's capabilities from a dataset's artifacts folder, so that la3d's remote backend is
tested against a real peer of the Open Inference Protocol rather than only against its own
in-test server:

- `relative`: input `image` (BYTES, a base64 PNG as la3d sends it); outputs `depth` FP32
  [H, W] (the image's `relative_depth.npy`) and `intrinsics` FP64 [3, 3] (its
  `cam_params.json` K, normalised as MoGe's);
- `metric`: input `image` and `focal_px`; output `depth` FP32 [H, W] (`metric_depth.npy`);
- `super_resolution`: `image` -> `image`, 4 times larger (nearest neighbour);
- `amodal`: `image` (RGBA crop), `prompt` -> `image`, the crop itself (nothing to complete);
- `elevation`: `image` (RGBA crop) -> `elevation_deg` FP32 [1] (`objects/<id>.elevation.json`);
- `image_to_3d`: `image` (RGBA crop) -> `mesh` BYTES [1] (`objects/<id>.glb`);
- `matcher`: `query`, `reference` -> `matches` FP32 [16, 4], a 4 x 4 grid of corresponding
  fractions of each image's size (a fixed rule the test checks the answer against);
- `segmentation`: `image`, `boxes` FP32 [N, 4] -> `masks` BOOL [N, H, W] (the annotation of
  that image whose COCO `bbox` is nearest each box, decoded from `instances.json`) and
  `scores` FP32 [N].

Which image a request is about is found from its pixels: the server decodes every image of
the dataset at start (PNG, so its decoder and la3d's agree exactly) and keys them by a
hash of the pixels. Which object a crop shows is found the way a person would: the crop
is compared, at 32 x 32, with every annotation's mask and pixels cut the way la3d's crop
is described (a square around the mask in which its longer side fills 70 %), and the
nearest wins. Outputs go back in the binary tensor data extension when the request asks
for it (`binary_data_output`), else as JSON (BYTES as base64 text).

    python scripts/kserve_artifacts.py --images DIR --artifacts DIR --coco FILE --port PORT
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


def decode_image(value, mode="RGB") -> np.ndarray:
    """A BYTES element holding a PNG; `mode` None keeps the image's own (RGBA crops)."""
    if isinstance(value, (bytes, bytearray)):
        raw = bytes(value)
        # A BYTES element sent with content_type base64 reaches the model as text.
        try:
            raw = base64.b64decode(raw, validate=True)
        except Exception:
            pass
    else:
        raw = base64.b64decode(value)
    image = Image.open(io.BytesIO(raw))
    return np.array(image.convert(mode) if mode else image)


def rle_counts(text: str) -> list:
    """COCO's compressed RLE string to run lengths (maskApi.c's rleFrString)."""
    counts, p = [], 0
    while p < len(text):
        x, k, more = 0, 0, True
        while more:
            c = ord(text[p]) - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def decode_mask(segmentation, height: int, width: int) -> np.ndarray:
    counts = segmentation["counts"]
    if isinstance(counts, str):
        counts = rle_counts(counts)
    flat = np.zeros(height * width, dtype=bool)
    at, value = 0, False
    for run in counts:
        flat[at : at + run] = value
        at += run
        value = not value
    return flat.reshape(width, height).T  # column-major


def crop_feature(rgb: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Premultiplied RGB and alpha at 32 x 32, in [0, 1]."""
    small = lambda a: np.asarray(Image.fromarray(a).resize((32, 32), Image.BILINEAR), dtype=np.float64) / 255.0
    a = small((alpha * 255).astype(np.uint8))
    return np.concatenate([a.ravel(), (small(rgb) * a[..., None]).ravel()])


def object_feature(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    rows, cols = np.nonzero(mask)
    x0, x1, y0, y1 = cols.min(), cols.max(), rows.min(), rows.max()
    side = max(1, int(np.ceil(max(x1 - x0 + 1, y1 - y0 + 1) / 0.7)))
    left = int(np.floor((x0 + x1) / 2 - side / 2 + 0.5 + 0.5))
    top = int(np.floor((y0 + y1) / 2 - side / 2 + 0.5 + 0.5))
    h, w = mask.shape
    region = np.zeros((side, side, 3), dtype=np.uint8)
    alpha = np.zeros((side, side), dtype=bool)
    sx0, sy0 = max(left, 0), max(top, 0)
    sx1, sy1 = min(left + side, w), min(top + side, h)
    region[sy0 - top : sy1 - top, sx0 - left : sx1 - left] = rgb[sy0:sy1, sx0:sx1]
    alpha[sy0 - top : sy1 - top, sx0 - left : sx1 - left] = mask[sy0:sy1, sx0:sx1]
    return crop_feature(region, alpha)


class Dataset:
    """The images by pixel hash, and every annotation's mask, box and crop feature."""

    def __init__(self, images: str, coco: str):
        with open(coco) as f:
            instances = json.load(f)
        self.index, self.objects = {}, []
        by_id = {}
        for image in instances["images"]:
            rgb = np.array(Image.open(os.path.join(images, image["file_name"])).convert("RGB"))
            stem = os.path.splitext(os.path.basename(image["file_name"]))[0]
            self.index[pixel_key(rgb)] = stem
            by_id[image["id"]] = (stem, rgb)
        for a in instances["annotations"]:
            stem, rgb = by_id[a["image_id"]]
            mask = decode_mask(a["segmentation"], rgb.shape[0], rgb.shape[1])
            if not mask.any():
                continue
            x, y, w, h = a["bbox"]
            self.objects.append(
                {"stem": stem, "id": a["id"], "mask": mask, "box": np.array([x, y, x + w, y + h]),
                 "feature": object_feature(rgb, mask)}
            )

    def object_of(self, rgba: np.ndarray) -> dict:
        feature = crop_feature(rgba[..., :3], rgba[..., 3] > 127)
        return min(self.objects, key=lambda o: float(np.sum((o["feature"] - feature) ** 2)))


class ArtifactsModel(Model):
    def __init__(self, name: str, dataset: Dataset, artifacts: str):
        super().__init__(name)
        self.dataset = dataset
        self.index = dataset.index
        self.artifacts = artifacts
        self.ready = True

    def image(self, payload: InferRequest, name: str = "image") -> np.ndarray:
        tensor = next(i for i in payload.inputs if i.name == name)
        return decode_image(tensor.data[0], mode=None)

    def bytes_output(self, name, raw: bytes, payload):
        if payload.use_binary_outputs:
            out = InferOutput(name=name, shape=[1], datatype="BYTES")
            out.set_data_from_numpy(np.array([raw], dtype=np.object_), binary_data=True)
            return out
        return InferOutput(name=name, shape=[1], datatype="BYTES", data=[base64.b64encode(raw).decode()])

    def png_output(self, name, array: np.ndarray, payload):
        buffer = io.BytesIO()
        Image.fromarray(array).save(buffer, format="PNG")
        return self.bytes_output(name, buffer.getvalue(), payload)

    def object_outputs(self, payload: InferRequest) -> list:
        """The capabilities of one object crop."""
        if self.name == "super_resolution":
            rgb = self.image(payload)
            return [self.png_output("image", rgb.repeat(4, axis=0).repeat(4, axis=1), payload)]
        if self.name == "amodal":
            return [self.png_output("image", self.image(payload), payload)]
        if self.name == "matcher":
            q, r = self.image(payload, "query"), self.image(payload, "reference")
            grid = [(i + 0.5) / 4 for i in range(4)]
            rows = [[u * q.shape[1], v * q.shape[0], u * r.shape[1], v * r.shape[0]] for v in grid for u in grid]
            return [self.output("matches", np.array(rows), payload)]
        found = self.dataset.object_of(self.image(payload))
        folder = os.path.join(self.artifacts, found["stem"], "objects")
        if self.name == "elevation":
            with open(os.path.join(folder, f"{found['id']}.elevation.json")) as f:
                elevation = json.load(f)["elevation_deg"]
            return [self.output("elevation_deg", np.array([elevation]), payload)]
        with open(os.path.join(folder, f"{found['id']}.glb"), "rb") as f:
            return [self.bytes_output("mesh", f.read(), payload)]

    def segmentation_outputs(self, payload: InferRequest) -> list:
        stem = self.stem_of(payload)
        boxes = next(i for i in payload.inputs if i.name == "boxes").as_numpy().reshape(-1, 4)
        candidates = [o for o in self.dataset.objects if o["stem"] == stem]
        chosen = [min(candidates, key=lambda o: float(np.abs(o["box"] - b).sum())) for b in boxes]
        masks = np.stack([o["mask"] for o in chosen])
        out = InferOutput(name="masks", shape=list(masks.shape), datatype="BOOL")
        out.set_data_from_numpy(masks, binary_data=payload.use_binary_outputs)
        return [out, self.output("scores", np.full(len(chosen), 0.9), payload)]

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
        if self.name == "segmentation":
            return self.respond(payload, self.segmentation_outputs(payload))
        if self.name not in ("relative", "metric"):
            return self.respond(payload, self.object_outputs(payload))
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
        return self.respond(payload, outputs)

    def respond(self, payload: InferRequest, outputs: list) -> InferResponse:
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
    parser.add_argument("--coco", required=True)
    parser.add_argument("--port", type=int, required=True)
    args, _ = parser.parse_known_args()
    dataset = Dataset(args.images, args.coco)
    names = ("relative", "metric", "super_resolution", "amodal", "elevation", "image_to_3d", "matcher", "segmentation")
    models = [ArtifactsModel(n, dataset, args.artifacts) for n in names]
    ModelServer(http_port=args.port, grpc_port=args.port + 1, enable_grpc=False, workers=1).start(models)


if __name__ == "__main__":
    main()
