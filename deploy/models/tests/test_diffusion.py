"""The diffusion servers against each pipeline's own call (diffusers), on pipelines of the
real classes with narrow random-weight parts (seeded), saved with `save_pretrained` and
loaded by `from_pretrained` as a user's folder or hub id is:

- the x4 upscaler: a photo of a size that is no multiple of the VAE's factor comes back
  exactly four times its size, equal to the pipeline's answer on the edge-padded photo;
- InstructPix2Pix (amodal completion): the crop put on white, the category as the prompt,
  the paper's guidance; equal to the pipeline's answer, alpha as the module says;
- Shap-E (image to 3D): a GLB whose vertices are Shap-E's mesh turned +Z up to +Y up,
  faces and vertex colours its own.
"""

from __future__ import annotations

import base64
import io
import json
import urllib.error
import urllib.request

import numpy as np
import pytest
import torch
from PIL import Image

import tiny
from serving import BATCHED, at_once, image_tensor, photo, server as serve

STEPS = 3


@pytest.fixture(scope="module")
def diffusion_servers(tmp_path_factory):
    d = tmp_path_factory.mktemp("diffusion")
    tiny.write_upscaler(str(d / "upscaler"), seed=41)
    tiny.write_instruct_pix2pix(str(d / "ip2p"), seed=42)
    tiny.write_shap_e(str(d / "shap-e"), seed=44)
    print("upscaler seeded 41, InstructPix2Pix 42, Shap-E 44")
    models = [
        {"name": "upscale", "architecture": "sd-x4-upscaler", "weights": str(d / "upscaler"),
         "options": {"num_inference_steps": STEPS}},
        {"name": "amodal", "architecture": "instruct-pix2pix", "weights": str(d / "ip2p"),
         "options": {"num_inference_steps": STEPS}},
        {"name": "mesh", "architecture": "shap-e", "weights": str(d / "shap-e"),
         "options": {"num_inference_steps": STEPS, "frame_size": 32}},
        {"name": "upscale_batched", "architecture": "sd-x4-upscaler", "weights": str(d / "upscaler"),
         "options": {"num_inference_steps": STEPS, **BATCHED}},
        {"name": "amodal_batched", "architecture": "instruct-pix2pix", "weights": str(d / "ip2p"),
         "options": {"num_inference_steps": STEPS, **BATCHED}},
        {"name": "mesh_batched", "architecture": "shap-e", "weights": str(d / "shap-e"),
         "options": {"num_inference_steps": STEPS, "frame_size": 32, **BATCHED}},
    ]
    with serve(models, d) as base:
        yield base, d


def post(base, model, inputs, binary=False):
    return post_answer(base, model, inputs, binary)[0]


def post_answer(base, model, inputs, binary=False):
    """The answer's one element (its bytes) and the answer's parameters."""
    body = {"id": "t", "inputs": inputs}
    if binary:
        body["parameters"] = {"binary_data_output": True}
    request = urllib.request.Request(f"{base}/v2/models/{model}/infer", data=json.dumps(body).encode(),
                                     headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(request, timeout=600) as r:
        raw = r.read()
        header = int(r.headers.get("Inference-Header-Content-Length") or len(raw))
    answer = json.loads(raw[:header])
    (out,) = answer["outputs"]
    if binary:
        size = out["parameters"]["binary_data_size"]
        element = raw[header:header + size]
        assert int.from_bytes(element[:4], "little") == size - 4
        return element[4:], answer.get("parameters", {})
    assert out["datatype"] == "BYTES" and out["parameters"]["content_type"] == "base64"
    return base64.b64decode(out["data"][0]), answer.get("parameters", {})


def rgba_crop(size: int) -> np.ndarray:
    rgb = photo(size, size)
    alpha = np.zeros((size, size, 1), np.uint8)
    alpha[size // 4: 3 * size // 4, size // 5: 4 * size // 5] = 255
    return np.concatenate([rgb, alpha], axis=2)


def own_generator():
    return torch.Generator().manual_seed(0)


def own_upscale(d, rgb):
    from diffusers import StableDiffusionUpscalePipeline

    pipe = StableDiffusionUpscalePipeline.from_pretrained(str(d / "upscaler"))
    # The server pads to the VAE's factor (4) by repeating the last row and column.
    padded = np.pad(rgb, ((0, 2), (0, 3), (0, 0)), mode="edge")
    own = pipe(prompt="", image=Image.fromarray(padded), num_inference_steps=STEPS, guidance_scale=0.0,
               noise_level=20, generator=own_generator()).images[0]
    assert own.size == (160, 112)
    return np.asarray(own)[:104, :148]


def test_the_upscale_is_the_pipelines_own_at_four_times_the_size(diffusion_servers):
    base, d = diffusion_servers
    rgb = photo(37, 26)
    ours = np.asarray(Image.open(io.BytesIO(post(base, "upscale", [image_tensor(rgb)]))))
    assert ours.shape == (104, 148, 3)
    assert np.abs(ours.astype(int) - own_upscale(d, rgb)).max() == 0


def test_concurrent_upscales_run_as_one_batch_each_with_its_own_noise(diffusion_servers):
    base, d = diffusion_servers
    images = [np.clip(photo(37, 26).astype(int) + 40 * k, 0, 255).astype(np.uint8) for k in range(3)]
    answers = at_once([lambda rgb=rgb: post_answer(base, "upscale_batched", [image_tensor(rgb)]) for rgb in images])
    assert [a[1].get("batch_size") for a in answers] == [3, 3, 3]
    for rgb, (data, _) in zip(images, answers):
        ours = np.asarray(Image.open(io.BytesIO(data))).astype(int)
        # The batch's arithmetic may differ from one image alone in the last bits.
        assert np.abs(ours - own_upscale(d, rgb)).max() <= 1


def own_completion(d, crop, prompt):
    from diffusers import StableDiffusionInstructPix2PixPipeline

    pipe = StableDiffusionInstructPix2PixPipeline.from_pretrained(str(d / "ip2p"))
    alpha = crop[..., 3:] / 255.0
    on_white = np.round(crop[..., :3] * alpha + 255 * (1 - alpha)).astype(np.uint8)
    return np.asarray(pipe(prompt, image=Image.fromarray(on_white), num_inference_steps=STEPS,
                           image_guidance_scale=1.5, guidance_scale=8.5, generator=own_generator()).images[0])


def prompt_tensor(text):
    return {"name": "prompt", "shape": [1], "datatype": "BYTES", "data": [text]}


def test_concurrent_completions_run_as_one_batch_each_with_its_prompt(diffusion_servers):
    base, d = diffusion_servers
    cases = [(rgba_crop(64), "chair"), (rgba_crop(64)[::-1].copy(), "person"), (rgba_crop(64)[:, ::-1].copy(), "cup")]
    answers = at_once([lambda c=c: post_answer(base, "amodal_batched", [image_tensor(c[0]), prompt_tensor(c[1])])
                       for c in cases])
    assert [a[1].get("batch_size") for a in answers] == [3, 3, 3]
    for (crop, prompt), (data, _) in zip(cases, answers):
        ours = np.asarray(Image.open(io.BytesIO(data))).astype(int)
        assert np.abs(ours[..., :3] - own_completion(d, crop, prompt)).max() <= 1


def test_the_completion_is_the_pipelines_own_on_white(diffusion_servers):
    base, d = diffusion_servers
    crop = rgba_crop(64)
    prompt = prompt_tensor("chair")
    ours = np.asarray(Image.open(io.BytesIO(post(base, "amodal", [image_tensor(crop), prompt], binary=True))))
    assert ours.shape == (64, 64, 4)
    own = own_completion(d, crop, "chair")
    assert np.abs(ours[..., :3].astype(int) - own).max() == 0
    filled = (255 - own.astype(int)).max(axis=2) > 12
    assert (ours[..., 3] == np.where(filled | (crop[..., 3] == 255), 255, 0)).all()
    assert (ours[..., 3][crop[..., 3] == 255] == 255).all()


def test_concurrent_crops_each_get_their_own_mesh_one_at_a_time(diffusion_servers):
    base, d = diffusion_servers
    crops = [rgba_crop(64), rgba_crop(48), rgba_crop(64)[::-1].copy()]
    answers = at_once([lambda c=c: post_answer(base, "mesh_batched", [image_tensor(c)], binary=True) for c in crops])
    # diffusers' Shap-E fails on a batch of images: the server runs it one crop at a time.
    assert [a[1].get("batch_size") for a in answers] == [1, 1, 1]
    for crop, (glb, _) in zip(crops, answers):
        assert_shap_es_own(d, crop, glb)


def test_the_mesh_is_shap_es_own_turned_to_y_up(diffusion_servers):
    base, d = diffusion_servers
    crop = rgba_crop(64)
    assert_shap_es_own(d, crop, post(base, "mesh", [image_tensor(crop)], binary=True))


def assert_shap_es_own(d, crop, glb):
    import trimesh
    from diffusers import ShapEImg2ImgPipeline

    assert glb[:4] == b"glTF"
    served = trimesh.load(io.BytesIO(glb), file_type="glb", force="mesh", process=False)
    pipe = ShapEImg2ImgPipeline.from_pretrained(str(d / "shap-e"))
    alpha = crop[..., 3:] / 255.0
    on_white = np.round(crop[..., :3] * alpha + 255 * (1 - alpha)).astype(np.uint8)
    own = pipe(Image.fromarray(on_white), num_inference_steps=STEPS, frame_size=32, guidance_scale=3.0,
               output_type="mesh", generator=own_generator()).images[0]
    verts = own.verts.numpy()
    assert len(own.faces) > 0, "the random Shap-E made no surface"
    expected = np.stack([verts[:, 0], verts[:, 2], -verts[:, 1]], axis=1)
    assert served.vertices.shape == expected.shape
    assert np.abs(served.vertices - expected).max() <= 1e-6
    assert (served.faces == own.faces.numpy()).all()
    colours = np.stack([own.vertex_channels[c].numpy() for c in "RGB"], axis=1)
    assert np.abs(served.visual.vertex_colors[:, :3] / 255.0 - colours).max() <= 0.5 / 255 + 1e-6


def test_a_prompt_with_a_nul_is_bad_input(diffusion_servers):
    base, _ = diffusion_servers
    prompt = {"name": "prompt", "shape": [1], "datatype": "BYTES", "data": ["ch\u0000air"]}
    with pytest.raises(urllib.error.HTTPError) as e:
        post(base, "amodal", [image_tensor(rgba_crop(16)), prompt])
    assert e.value.code == 400, e.value.read()
