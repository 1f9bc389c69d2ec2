"""Checkpoints of the real MoGe architectures with random weights, small enough for CPU
tests: written in the layout MoGe's own `from_pretrained` reads (`model_config` and
`model`), so the servers load them exactly as they load a user's weights. Seeded."""

from __future__ import annotations

import torch

WIDTHS = [64, 32, 16, 16, 8]


def _stack(dim_in, dim_out):
    return {
        "dim_in": dim_in,
        "dim_out": dim_out,
        "dim_res_blocks": WIDTHS,
        "num_res_blocks": [0, 1, 1, 1, 0],
        "res_block_in_norm": "none",
        "res_block_hidden_norm": "none",
        "resamplers": ["conv_transpose", "conv_transpose", "conv_transpose", "bilinear"],
    }


def v2_config() -> dict:
    """MoGe-2's training configuration with the smallest DINOv2 and narrow heads."""
    head = lambda out: _stack(WIDTHS, [None, None, None, None, out])
    return {
        "encoder": {"backbone": "dinov2_vits14", "intermediate_layers": [2, 5, 8, 11], "dim_out": 64},
        "neck": _stack([66, 2, 2, 2, 2], None),
        "points_head": head(3),
        "normal_head": head(3),
        "mask_head": head(1),
        "scale_head": {"dims": [384, 64, 1]},
        "remap_output": "exp",
        "num_tokens_range": [1200, 3600],
    }


def v1_config() -> dict:
    return {
        "encoder": "dinov2_vits14",
        "intermediate_layers": 4,
        "dim_proj": 128,
        "dim_upsample": [64, 32, 32],  # GroupNorm groups of 32 channels
        "num_res_blocks": 1,
        "remap_output": "exp",
        "num_tokens_range": [1200, 2500],
    }


def write_checkpoint(architecture: str, path: str, seed: int, poison: bool = False) -> None:
    """`poison` sets every weight to NaN: a model that answers NaN."""
    torch.manual_seed(seed)
    if architecture == "moge-1":
        from moge.model.v1 import MoGeModel

        config = v1_config()
    else:
        from moge.model.v2 import MoGeModel

        config = v2_config()
    model = MoGeModel(**config)
    state = model.state_dict()
    if architecture == "moge-1":
        # MoGe-1's mask head answers scores against 0.5 (no sigmoid): random weights put
        # nearly every pixel below it; a bias of 1 keeps most valid, as trained weights do.
        state["head.output_block.1.2.bias"] += 1.0
    if poison:
        state = {k: torch.full_like(v, float("nan")) if v.is_floating_point() else v for k, v in state.items()}
    torch.save({"model_config": config, "model": state}, path)


def write_sam_checkpoint(path: str, seed: int) -> None:
    """SAM ViT-B (the smallest of the paper's three) with random weights, as the state dict
    `sam_model_registry` loads from a `.pth`."""
    from segment_anything import build_sam_vit_b

    torch.manual_seed(seed)
    torch.save(build_sam_vit_b(checkpoint=None).state_dict(), path)


def write_depth_pro(folder: str, seed: int) -> None:
    """Depth Pro's architecture (patch, image and field-of-view encoders, each a DINOv2)
    made small: 64-pixel patches of 16, 32-wide encoders of 4 layers; 0.5 M parameters.
    Written with `save_pretrained`, the model and its image processor (256 x 256 input,
    four times the patch as Depth Pro's 1536 is of its 384)."""
    from transformers import DepthProConfig, DepthProForDepthEstimation, DepthProImageProcessor

    torch.manual_seed(seed)
    encoder = dict(model_type="dinov2", hidden_size=32, num_hidden_layers=4, num_attention_heads=2,
                   patch_size=16, image_size=64, intermediate_size=64)
    config = DepthProConfig(
        patch_size=64, fusion_hidden_size=32, intermediate_hook_ids=[3, 1], intermediate_feature_dims=[32, 32],
        scaled_images_feature_dims=[32, 32, 16], use_fov_model=True,
        image_model_config=dict(encoder), patch_model_config=dict(encoder), fov_model_config=dict(encoder),
    )
    DepthProForDepthEstimation(config).eval().save_pretrained(folder)
    DepthProImageProcessor(size={"height": 256, "width": 256}).save_pretrained(folder)


def write_loftr_checkpoint(path: str, seed: int) -> None:
    """LoFTR's full architecture (kornia's default configuration), random weights, in the
    layout of LoFTR's own `.ckpt` files (`{"state_dict": ...}`)."""
    import kornia.feature as KF

    torch.manual_seed(seed)
    model = KF.LoFTR(pretrained=None)
    torch.save({"state_dict": model.state_dict()}, path)


def clip_tokenizer():
    """A CLIP tokenizer whose vocabulary is the 256 byte symbols of byte-level BPE (each
    alone and word-final) with no merges: the hub's tiny test tokenizers cannot be fetched."""
    from transformers import CLIPTokenizer

    # GPT-2's byte-to-symbol table: printable bytes map to themselves, the rest above 255.
    printable = list(range(ord("!"), ord("~") + 1)) + list(range(0xA1, 0xAC + 1)) + list(range(0xAE, 0xFF + 1))
    extra = [b for b in range(256) if b not in printable]
    symbols = [chr(b) for b in printable] + [chr(256 + i) for i in range(len(extra))]
    vocab = {s: i for i, s in enumerate(symbols + [s + "</w>" for s in symbols])}
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    return CLIPTokenizer(vocab=vocab, merges=[], model_max_length=77)


def _text_encoder(tokenizer):
    from transformers import CLIPTextConfig, CLIPTextModel

    return CLIPTextModel(CLIPTextConfig(
        bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id, pad_token_id=tokenizer.pad_token_id,
        hidden_size=32, intermediate_size=37, num_attention_heads=4, num_hidden_layers=2, vocab_size=len(tokenizer),
        max_position_embeddings=77, projection_dim=32))


def write_upscaler(folder: str, seed: int) -> None:
    """`StableDiffusionUpscalePipeline` with the x4 upscaler's shape (a UNet on the image and
    its noised latents, 7 channels in; a VAE of three levels, x4) and narrow layers, its
    attention cross-attention only and none in the VAE's middle: self-attention over a
    400-pixel crop's 160,000 latents would take minutes on CPU."""
    from diffusers import (AutoencoderKL, DDIMScheduler, DDPMScheduler, StableDiffusionUpscalePipeline,
                           UNet2DConditionModel)

    torch.manual_seed(seed)
    tokenizer = clip_tokenizer()
    unet = UNet2DConditionModel(
        block_out_channels=(32, 32, 64), layers_per_block=1, sample_size=32, in_channels=7, out_channels=4,
        down_block_types=("DownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D"),
        up_block_types=("CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "UpBlock2D"), cross_attention_dim=32,
        attention_head_dim=8, use_linear_projection=True, num_class_embeds=1000, norm_num_groups=8,
        only_cross_attention=True)
    vae = AutoencoderKL(block_out_channels=[16, 16, 32], in_channels=3, out_channels=3,
                        down_block_types=["DownEncoderBlock2D"] * 3, up_block_types=["UpDecoderBlock2D"] * 3,
                        latent_channels=4, norm_num_groups=8, scaling_factor=0.08333, mid_block_add_attention=False)
    pipe = StableDiffusionUpscalePipeline(
        vae=vae, text_encoder=_text_encoder(tokenizer), tokenizer=tokenizer, unet=unet,
        low_res_scheduler=DDPMScheduler(beta_schedule="scaled_linear", beta_start=0.0001, beta_end=0.02),
        scheduler=DDIMScheduler(prediction_type="v_prediction", beta_schedule="scaled_linear"), max_noise_level=350)
    pipe.save_pretrained(folder)


def write_instruct_pix2pix(folder: str, seed: int) -> None:
    """`StableDiffusionInstructPix2PixPipeline` with SD's shape (a UNet taking the latents and
    the image's, 8 channels; a VAE of four levels, /8) and narrow layers."""
    from diffusers import (AutoencoderKL, EulerAncestralDiscreteScheduler, StableDiffusionInstructPix2PixPipeline,
                           UNet2DConditionModel)

    torch.manual_seed(seed)
    tokenizer = clip_tokenizer()
    unet = UNet2DConditionModel(
        block_out_channels=(32, 64), layers_per_block=1, sample_size=32, in_channels=8, out_channels=4,
        down_block_types=("DownBlock2D", "CrossAttnDownBlock2D"), up_block_types=("CrossAttnUpBlock2D", "UpBlock2D"),
        cross_attention_dim=32, norm_num_groups=8)
    vae = AutoencoderKL(block_out_channels=[8, 8, 16, 16], in_channels=3, out_channels=3,
                        down_block_types=["DownEncoderBlock2D"] * 4, up_block_types=["UpDecoderBlock2D"] * 4,
                        latent_channels=4, norm_num_groups=8)
    pipe = StableDiffusionInstructPix2PixPipeline(
        vae=vae, text_encoder=_text_encoder(tokenizer), tokenizer=tokenizer, unet=unet,
        scheduler=EulerAncestralDiscreteScheduler(beta_schedule="scaled_linear"), safety_checker=None,
        feature_extractor=None, requires_safety_checker=False)
    pipe.save_pretrained(folder)


def write_shap_e(folder: str, seed: int) -> None:
    """`ShapEImg2ImgPipeline` with Shap-E's parts (a CLIP image encoder, the prior
    transformer, the NeRF/SDF renderer and its Heun scheduler) at narrow widths."""
    from diffusers import HeunDiscreteScheduler, PriorTransformer, ShapEImg2ImgPipeline
    from diffusers.pipelines.shap_e import ShapERenderer
    from transformers import CLIPImageProcessor, CLIPVisionConfig, CLIPVisionModel

    torch.manual_seed(seed)
    width, image_size, patch = 16, 32, 4
    tokens = (image_size // patch) ** 2
    encoder = CLIPVisionModel(CLIPVisionConfig(
        hidden_size=width, image_size=image_size, projection_dim=width, intermediate_size=24, num_attention_heads=2,
        num_channels=3, num_hidden_layers=2, patch_size=patch))
    processor = CLIPImageProcessor(
        crop_size=image_size, do_center_crop=True, do_normalize=True, do_resize=True, size=image_size, resample=3,
        image_mean=[0.48145466, 0.4578275, 0.40821073], image_std=[0.26862954, 0.26130258, 0.27577711])
    latent, renderer_width = 16, 8
    prior = PriorTransformer(
        num_attention_heads=2, attention_head_dim=16, embedding_dim=latent, num_embeddings=tokens,
        embedding_proj_dim=width, time_embed_dim=latent * 4, num_layers=1, clip_embed_dim=latent * 2,
        additional_embeddings=0, time_embed_act_fn="gelu", norm_in_type="layer", embedding_proj_norm_type="layer",
        encoder_hid_proj_type=None, added_emb_type=None)
    renderer = ShapERenderer(
        param_shapes=((renderer_width, 93), (renderer_width, 8), (renderer_width, 8), (renderer_width, 8)),
        d_latent=latent, d_hidden=renderer_width, n_output=12, background=(0.1, 0.1, 0.1))
    scheduler = HeunDiscreteScheduler(beta_schedule="exp", num_train_timesteps=1024, prediction_type="sample",
                                      use_karras_sigmas=True, clip_sample=True, clip_sample_range=1.0)
    # The marching-cubes table is a buffer of the checkpoint (Shap-E's own weights carry it);
    # a new renderer has zeros there and meshes nothing.
    cases, masks = marching_cubes_table()
    renderer.mesh_decoder.cases.copy_(cases)
    renderer.mesh_decoder.masks.copy_(masks)
    # Random weights make a signed distance that crosses zero everywhere (millions of faces
    # of noise at Shap-E's 128^3 grid); lowered, it leaves a few small closed surfaces, as a
    # real model's smooth field does.
    with torch.no_grad():
        renderer.mlp.mlp[-1].bias[0] -= 0.2
    pipe = ShapEImg2ImgPipeline(prior=prior, image_encoder=encoder, image_processor=processor,
                                shap_e_renderer=renderer, scheduler=scheduler)
    pipe.save_pretrained(folder)


def marching_cubes_table():
    """The classic marching-cubes table in the layout of diffusers' `MeshDecoder`: for each
    of the 256 corner states (corner x, y, z is bit x + 2y + 4z, set where the field is
    positive) up to five triangles of cube edges, numbered x-edges 0-3 at (y, z) = (0, 0),
    (1, 0), (0, 1), (1, 1), then y-edges 4-7 at (x, z), then z-edges 8-11 at (x, y). Each case
    is scikit-image's Lorensen marching cubes on that one cube."""
    import numpy as np
    from skimage.measure import marching_cubes

    cases = torch.zeros(256, 5, 3, dtype=torch.long)
    masks = torch.zeros(256, 5, dtype=torch.bool)
    for c in range(1, 255):
        cube = np.array([[[1.0 if c >> (x + 2 * y + 4 * z) & 1 else -1.0 for z in (0, 1)] for y in (0, 1)]
                         for x in (0, 1)])
        verts, faces, _, _ = marching_cubes(cube, 0.0, method="lorensen")
        edges = []
        for x, y, z in np.round(verts * 2).astype(int):
            if x == 1:
                edges.append(y // 2 + z)
            elif y == 1:
                edges.append(4 + x // 2 + z)
            else:
                edges.append(8 + x // 2 + y)
        for k, face in enumerate(faces):
            # scikit-image winds its faces inward for a field positive inside: turned outward.
            cases[c, k] = torch.tensor([edges[face[0]], edges[face[2]], edges[face[1]]])
            masks[c, k] = True
    return cases, masks


def write_every_stage(folder: str, seed: int) -> None:
    """The architectures that serve an object's stages after its scene, each seeded from
    `seed`: the x4 upscaler, InstructPix2Pix, Shap-E and LoFTR (`loftr.ckpt`)."""
    import os

    os.makedirs(folder, exist_ok=True)
    write_upscaler(os.path.join(folder, "upscaler"), seed + 1)
    write_instruct_pix2pix(os.path.join(folder, "ip2p"), seed + 2)
    write_shap_e(os.path.join(folder, "shap-e"), seed + 3)
    write_loftr_checkpoint(os.path.join(folder, "loftr.ckpt"), seed + 4)


def write_owlv2(folder: str, seed: int) -> None:
    """`Owlv2ForObjectDetection` and its processor, narrow (a 64-pixel ViT of 16-pixel
    patches, two layers each side) with the byte-level CLIP tokenizer, by `save_pretrained`."""
    from transformers import Owlv2Config, Owlv2ForObjectDetection, Owlv2ImageProcessor, Owlv2Processor

    torch.manual_seed(seed)
    tokenizer = clip_tokenizer()
    config = Owlv2Config(
        text_config={"vocab_size": len(tokenizer), "hidden_size": 32, "intermediate_size": 37, "num_hidden_layers": 2,
                     "num_attention_heads": 4, "max_position_embeddings": 64, "bos_token_id": tokenizer.bos_token_id,
                     "eos_token_id": tokenizer.eos_token_id, "pad_token_id": tokenizer.pad_token_id},
        vision_config={"hidden_size": 32, "intermediate_size": 37, "num_hidden_layers": 2, "num_attention_heads": 4,
                       "image_size": 64, "patch_size": 16},
        projection_dim=32)
    model = Owlv2ForObjectDetection(config).eval()
    # Random box-head weights push every box to a zero-width edge; shrunk, the boxes are
    # OWLv2's own per-patch priors moved a little, which la3d can segment and label.
    with torch.no_grad():
        model.box_head.dense2.weight.mul_(0.01)
    # Single-byte tokens make "a photo of a chair" 20 tokens where the real BPE makes 7.
    tokenizer.model_max_length = 64
    processor = Owlv2Processor(image_processor=Owlv2ImageProcessor(size={"height": 64, "width": 64}),
                               tokenizer=tokenizer)
    model.save_pretrained(folder)
    processor.save_pretrained(folder)
