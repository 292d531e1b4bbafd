"""PowerBEV's parameter names (its ``PowerBEV`` model and the uncertainty weights its training module
adds; ``efficientnet-pytorch``'s names in the trunk) -> ours (``powerbev_net.PowerBEVNet``;
torchvision's in the trunk). Every tensor of one has exactly one counterpart of the same shape in
the other; PowerBEV's frozen grid parameters (``bev_resolution``, ``bev_start_position``,
``bev_dimension``, ``frustum``) are not weights: ``from_powerbev_state`` checks them against the
preset instead of loading them."""

from __future__ import annotations

import re

import torch

#: efficientnet-pytorch block part -> torchvision MBConv part, for blocks with an expansion conv
#: (every stage but the first) and without (the first stage: expand ratio 1).
_EXPANDED = {"_expand_conv": "0.0", "_bn0": "0.1", "_depthwise_conv": "1.0", "_bn1": "1.1",
             "_se_reduce": "2.fc1", "_se_expand": "2.fc2", "_project_conv": "3.0", "_bn2": "3.1"}
_UNEXPANDED = {"_depthwise_conv": "0.0", "_bn1": "0.1", "_se_reduce": "1.fc1", "_se_expand": "1.fc2",
               "_project_conv": "2.0", "_bn2": "2.1"}
#: Blocks per torchvision stage (features 1..7) of the trunks.
STAGE_BLOCKS = {"efficientnet_b4": (2, 4, 4, 6, 6, 8, 2), "efficientnet_b0": (1, 2, 2, 3, 3, 4, 1)}
#: PowerBEV's constant tensors (nn.Parameter with requires_grad False): grid and frustum.
GRID_KEYS = ("bev_resolution", "bev_start_position", "bev_dimension", "frustum")
_RESIDUAL = [(r"\.layers\.0\.", ".body.conv."), (r"\.layers\.1\.", ".body.norm."),
             (r"\.projection\.conv_skip_proj\.", ".skip.conv."), (r"\.projection\.bn_skip_proj\.", ".skip.norm.")]


class PowerBEVKeyError(ValueError):
    """A PowerBEV state dict that does not fit the preset's network (names them)."""


def _block_position(index: int, trunk: str) -> tuple[int, int]:
    for stage, count in enumerate(STAGE_BLOCKS[trunk], start=1):
        if index < count:
            return stage, index
        index -= count
    raise PowerBEVKeyError(f"EfficientNet block {index} beyond the trunk {trunk}")


def our_key(key: str, trunk: str = "efficientnet_b4") -> str:
    """One PowerBEV parameter name -> ours."""
    if key == "segmentation_weight":
        return "segmentation_uncertainty"
    if key == "flow_weight":
        return "flow_uncertainty"
    if key.startswith("encoder.backbone."):
        rest = key.removeprefix("encoder.backbone.")
        stem = {"_conv_stem": "0.0", "_bn0": "0.1"}
        head, _, tail = rest.partition(".")
        if head in stem:
            return f"encoder.trunk.features.{stem[head]}.{tail}"
        match = re.fullmatch(r"_blocks\.(\d+)\.(\w+)\.(.+)", rest)
        if not match:
            raise PowerBEVKeyError(f"unknown EfficientNet tensor {key!r}")
        stage, position = _block_position(int(match[1]), trunk)
        parts = _UNEXPANDED if stage == 1 else _EXPANDED
        if match[2] not in parts:
            raise PowerBEVKeyError(f"unknown EfficientNet tensor {key!r}")
        return f"encoder.trunk.features.{stage}.{position}.block.{parts[match[2]]}.{match[3]}"
    if key.startswith("encoder.upsampling_layer.conv."):
        return key.replace("encoder.upsampling_layer.conv.", "encoder.fuse.")
    if key.startswith("encoder.depth_layer."):
        return key.replace("encoder.depth_layer.", "encoder.depth_context.")
    match = re.fullmatch(r"stconv\.(segmentation|flow)_(branch|head)\.(.+)", key)
    if not match:
        raise PowerBEVKeyError(f"unknown PowerBEV tensor {key!r}")
    prefix, rest = f"{match[1]}_{match[2]}", match[3]
    rest = re.sub(r"^BEV_encoder\.conv\.(\d+)\.downconv_\d+_(\d+)\.",
                  lambda m: f"encoder.{m[1]}.{int(m[2]) - 1}.", rest)
    rest = re.sub(r"^BEV_predictor\.predictor\.", "predictor.", rest)
    rest = re.sub(r"^BEV_decoder\.conv\.(\d+)\.upconv_\d+_(\d+)\.", lambda m: f"decoder.{m[1]}.{int(m[2]) - 1}.", rest)
    rest = re.sub(r"^head\.", "blocks.", rest)
    rest = re.sub(r"^last_conv\.", "out.", rest)
    for pattern, replacement in _RESIDUAL:
        rest = re.sub(pattern, replacement, "." + rest)[1:]
    return f"{prefix}.{rest}"


def _listed(keys, limit: int = 4) -> str:
    keys = sorted(keys)
    return ", ".join(keys[:limit]) + (f" and {len(keys) - limit} more" if len(keys) > limit else "")


def from_powerbev_state(powerbev: dict[str, torch.Tensor], ours: dict[str, torch.Tensor], trunk: str,
                        grid: dict[str, torch.Tensor], source: str) -> dict[str, torch.Tensor]:
    """PowerBEV's model state (keys without the Lightning ``model.`` prefix) -> our state dict,
    strictly: every tensor of ours filled once with the same shape, nothing left over, and the
    grid tensors equal to ``grid`` (ours: the preset's). Raises PowerBEVKeyError naming ``source``."""
    mapped: dict[str, torch.Tensor] = {}
    for key, value in powerbev.items():
        if key in GRID_KEYS:
            if key in grid and (value.shape != grid[key].shape or not torch.allclose(value.float(), grid[key].float())):
                raise PowerBEVKeyError(f"{source}: its {key} {value.flatten()[:6].tolist()} differs from the "
                                       f"preset's {grid[key].flatten()[:6].tolist()}: another grid or image size")
            continue
        mapped[our_key(key, trunk)] = value
    missing, unexpected = set(ours) - set(mapped), set(mapped) - set(ours)
    if missing or unexpected:
        raise PowerBEVKeyError(f"{source}: does not fit the preset's PowerBEV: missing {_listed(missing) or 'none'}; "
                               f"unexpected {_listed(unexpected) or 'none'}")
    wrong = [k for k in ours if tuple(mapped[k].shape) != tuple(ours[k].shape)]
    if wrong:
        raise PowerBEVKeyError(f"{source}: shapes differ from the preset's for {_listed(wrong)} "
                               f"(e.g. {tuple(mapped[wrong[0]].shape)} vs {tuple(ours[wrong[0]].shape)})")
    return mapped
