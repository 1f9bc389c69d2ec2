"""Diffusion models (PyPI `diffusers`) behind three of la3d's capabilities. Each answer is
the pipeline's own call with the options below and a generator seeded per request
(`seed`, default 0), so one input always gives one answer. Weights: a folder written by
the pipeline's `save_pretrained` (the layout of its hub repository) or a hub id, read by
the pipeline's own `from_pretrained`.

- `sd-x4-upscaler` (`StableDiffusionUpscalePipeline`), `super_resolution`: the paper's
  InvSR is not packaged; this is the packaged x4 diffusion upscaler. Input `image` (PNG),
  output `image` four times its size. Options `prompt` (""), `num_inference_steps` (20),
  `guidance_scale` (0: no text guidance, la3d sends no text), `noise_level` (20).
- `instruct-pix2pix` (`StableDiffusionInstructPix2PixPipeline`), `amodal_completion`:
  Gen3DSR's amodal model is an InstructPix2Pix fine-tune, run with the paper's settings by
  default: `num_inference_steps` 50, `image_guidance_scale` 1.5, `guidance_scale` 8.5.
  Input `image` (the RGBA crop) and `prompt` (the category); the object is put on white
  (its hidden pixels are what the model fills), the answer is the pipeline's image with
  alpha 255 where it differs from white by more than `background_tolerance` (12) or the
  object was visible. la3d pastes the visible pixels back itself.
- `shap-e` (`ShapEImg2ImgPipeline`, `output_type="mesh"`), `image_to_3d`: the paper's
  TRELLIS is on PyPI as `trellis-3d` 0.1.0, whose wheel lacks the `trellis.modules`
  package its pipelines import (it cannot be imported); Shap-E is the packaged
  image-to-3D model that runs. Input `image` (the RGBA crop, put on white as Shap-E's
  examples are), output `mesh`: a GLB with vertex colours, +Y up (Shap-E's +Z up turned as
  diffusers' own GLB example does), la3d's mesh convention. Options
  `num_inference_steps` (64), `guidance_scale` (3.0), `frame_size` (256).
"""

from __future__ import annotations

import io

import numpy as np
import torch
from PIL import Image

from kserve import InferRequest, InferResponse, Model

from . import protocol

DEFAULTS = {
    "sd-x4-upscaler": {"prompt": "", "num_inference_steps": 20, "guidance_scale": 0.0, "noise_level": 20, "seed": 0},
    "instruct-pix2pix": {
        "num_inference_steps": 50, "image_guidance_scale": 1.5, "guidance_scale": 8.5,
        "background_tolerance": 12, "seed": 0,
    },
    "shap-e": {"num_inference_steps": 64, "guidance_scale": 3.0, "frame_size": 256, "seed": 0},
}
MAX_SIDE = 4096


def pipeline_class(architecture: str):
    import diffusers

    return {
        "sd-x4-upscaler": diffusers.StableDiffusionUpscalePipeline,
        "instruct-pix2pix": diffusers.StableDiffusionInstructPix2PixPipeline,
        "shap-e": diffusers.ShapEImg2ImgPipeline,
    }[architecture]


def load_pipeline(architecture: str, weights: str, device: str):
    pipe = pipeline_class(architecture).from_pretrained(weights)
    pipe.set_progress_bar_config(disable=True)
    return pipe.to(torch.device(device))


def settings(architecture: str, options: dict) -> dict:
    return {**DEFAULTS[architecture], **options}


def generator(pipe, seed: int) -> torch.Generator:
    return torch.Generator(device=pipe.device).manual_seed(int(seed))


def on_white(rgba: np.ndarray) -> np.ndarray:
    """The RGBA crop's object over a white background, RGB uint8."""
    alpha = rgba[..., 3:4].astype(np.float32) / 255.0
    return np.round(rgba[..., :3] * alpha + 255.0 * (1.0 - alpha)).astype(np.uint8)


class NotFinite(protocol.Unusable):
    """The pipeline's image has NaN or infinite values (its PIL output would hide them as 0)."""


class NoSurface(protocol.Unusable):
    """Shap-E's signed distance never crosses zero: no mesh."""


def to_uint8(images: np.ndarray) -> np.ndarray:
    """The pipeline's float image [0, 1] as its own `numpy_to_pil` makes it."""
    if not np.all(np.isfinite(images)):
        raise NotFinite("the pipeline's image came out NaN (are the weights right?)")
    return (images[0] * 255).round().astype("uint8")


def padded(pixels: np.ndarray, multiple: int) -> np.ndarray:
    """The image with its last rows and columns repeated up to a multiple of `multiple`: the
    pipelines round a size down to their VAE's factor by resizing, which would move every
    pixel; padding keeps them where la3d's crop geometry has them."""
    h, w = pixels.shape[:2]
    return np.pad(pixels, ((0, -h % multiple), (0, -w % multiple), (0, 0)), mode="edge")


def upscale(pipe, images: list[np.ndarray], o: dict) -> list[np.ndarray]:
    """The pipeline's call on a batch of images of one size, each with its own generator
    seeded as a single call's is."""
    out = pipe(prompt=[o["prompt"]] * len(images),
               image=[Image.fromarray(padded(rgb, pipe.vae_scale_factor)) for rgb in images],
               num_inference_steps=int(o["num_inference_steps"]), guidance_scale=float(o["guidance_scale"]),
               noise_level=int(o["noise_level"]), generator=[generator(pipe, o["seed"]) for _ in images],
               output_type="np")
    return [to_uint8(out.images[i : i + 1])[: 4 * rgb.shape[0], : 4 * rgb.shape[1]] for i, rgb in enumerate(images)]


def complete(pipe, items: list[tuple[np.ndarray, str]], o: dict) -> list[np.ndarray]:
    """The pipeline's call on a batch of crops of one size, each with its own prompt and
    generator."""
    out = pipe([prompt for _, prompt in items],
               image=[Image.fromarray(padded(on_white(rgba), pipe.vae_scale_factor)) for rgba, _ in items],
               num_inference_steps=int(o["num_inference_steps"]), image_guidance_scale=float(o["image_guidance_scale"]),
               guidance_scale=float(o["guidance_scale"]), generator=[generator(pipe, o["seed"]) for _ in items],
               output_type="np")
    answers = []
    for i, (rgba, _) in enumerate(items):
        h, w = rgba.shape[:2]
        rgb = to_uint8(out.images[i : i + 1])[:h, :w]
        filled = (255 - rgb.astype(np.int16)).max(axis=2) > int(o["background_tolerance"])
        alpha = np.where(filled | (rgba[..., 3] == 255), 255, 0).astype(np.uint8)
        answers.append(np.concatenate([rgb, alpha[..., None]], axis=2))
    return answers


def shap_e_mesh(pipe, crops: list[np.ndarray], o: dict):
    """Shap-E's own mesh for each crop (any sizes: its processor resizes them): vertices,
    faces and vertex colours in [0, 1]."""
    try:
        out = pipe([Image.fromarray(on_white(rgba)) for rgba in crops],
                   num_inference_steps=int(o["num_inference_steps"]), guidance_scale=float(o["guidance_scale"]),
                   frame_size=int(o["frame_size"]), output_type="mesh",
                   generator=[generator(pipe, o["seed"]) for _ in crops])
    except ValueError as e:
        # diffusers' texture step concatenates nothing when marching cubes found no vertex.
        if "non-empty list" in str(e):
            raise NoSurface("Shap-E found no surface in the image (are the weights right?)") from e
        raise
    meshes = []
    for mesh in out.images:
        verts = mesh.verts.detach().cpu().numpy().astype(np.float64)
        faces = mesh.faces.detach().cpu().numpy().astype(np.int64)
        colours = np.stack([mesh.vertex_channels[c].detach().cpu().numpy() for c in "RGB"], axis=1)
        meshes.append((verts, faces, colours))
    return meshes


def glb(verts: np.ndarray, faces: np.ndarray, colours: np.ndarray) -> bytes:
    """The mesh as GLB, turned from Shap-E's +Z up to glTF's +Y up (x, y, z) -> (x, z, -y)."""
    import trimesh

    turned = np.stack([verts[:, 0], verts[:, 2], -verts[:, 1]], axis=1)
    rgba = np.concatenate([np.clip(colours, 0.0, 1.0), np.ones((len(colours), 1))], axis=1)
    mesh = trimesh.Trimesh(vertices=turned, faces=faces, vertex_colors=np.round(rgba * 255).astype(np.uint8),
                           process=False)
    buffer = io.BytesIO()
    mesh.export(buffer, file_type="glb")
    return buffer.getvalue()


class DiffusionServed(Model):
    def __init__(self, spec):
        super().__init__(spec.name)
        self.spec = spec
        self.options = settings(spec.architecture, spec.options)
        self.pipe = None
        options = dict(spec.options)
        if spec.architecture == "shap-e":
            # diffusers 0.43's ShapEImg2ImgPipeline fails on a batch of images (the prior's
            # `torch.cat`: "Expected size 2 but got size 6"): one crop at a time.
            options["max_batch"] = 1
        self.batcher = protocol.Batcher(spec.name, spec.device, self._run, options)

    def load(self) -> bool:
        self.pipe = load_pipeline(self.spec.architecture, self.spec.weights, self.spec.device)
        self.ready = True
        return self.ready

    def request(self, payload: InferRequest):
        """The request's batch key (what the pipeline can stack) and its inputs."""
        arch = self.spec.architecture
        if arch == "sd-x4-upscaler":
            rgb = protocol.image_input(payload)
            if max(rgb.shape[:2]) * 4 > MAX_SIDE:
                raise protocol.InvalidInput(f"input `image`: {rgb.shape[1]}x{rgb.shape[0]} would upscale past "
                                            f"{MAX_SIDE} px a side")
            return rgb.shape, rgb
        rgba = protocol.image_input(payload, mode="RGBA")
        if arch == "instruct-pix2pix":
            return rgba.shape, (rgba, protocol.text_input(payload, "prompt"))
        return None, rgba

    def _run(self, items: list) -> list[tuple[str, bytes]]:
        arch, o = self.spec.architecture, self.options
        if arch == "sd-x4-upscaler":
            return [("image", self.checked(p)) for p in upscale(self.pipe, items, o)]
        if arch == "instruct-pix2pix":
            return [("image", self.checked(p)) for p in complete(self.pipe, items, o)]
        answers = []
        for verts, faces, colours in shap_e_mesh(self.pipe, items, o):
            if len(faces) == 0 or not np.all(np.isfinite(verts)):
                raise NoSurface("Shap-E found no surface in the image (are the weights right?)")
            answers.append(("mesh", glb(verts, faces, colours)))
        return answers

    def checked(self, pixels: np.ndarray) -> bytes:
        if pixels.size == 0:
            raise protocol.model_error(self.name, "the pipeline answered an empty image")
        return protocol.png_bytes(pixels)

    async def predict(self, payload: InferRequest, headers=None, response_headers=None) -> InferResponse:
        key, item = self.request(payload)
        (name, data), batch = await self.batcher.submit(key, item)
        return protocol.respond(self.name, payload, [protocol.bytes_output(name, data, payload)],
                                {"batch_size": batch})
