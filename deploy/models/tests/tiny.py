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
