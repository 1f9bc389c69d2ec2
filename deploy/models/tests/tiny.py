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
