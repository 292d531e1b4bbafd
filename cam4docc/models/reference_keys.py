"""Parameter names of the reference's OCFNet (github haomo-ai/Cam4DOcc: mmdet / mmdet3d modules)
<-> ours (the ``ocfnet-v1.*`` presets): ``reference_key(ours)`` and ``from_reference_state``, which
turns a reference state dict into one our model loads strictly."""

from __future__ import annotations

import re

import torch

#: Reference-only entries: constants its view transformer stores as frozen parameters (the
#: frustum and the grid's bounds), recomputed by ours from the config.
REFERENCE_CONSTANTS = re.compile(r"^img_view_transformer\.(frustum|dx|bx|nx)$")

_STREAMS = {"occupancy_stream": "occ", "flow_stream": "flow"}
_DEPTH = "lifting.depth_net."
_REF_DEPTH = "img_view_transformer.depth_net."

#: (our key pattern, reference key) in order; the first that matches is used.
_RULES: list[tuple[str, str]] = [
    (r"image_encoder\.trunk\.(.*)", r"img_backbone.\1"),  # torchvision's ResNet names are mmdet's
    (r"image_encoder\.neck\.(.*)", r"img_neck.\1"),
    (_DEPTH + r"reduce\.(.*)", _REF_DEPTH + r"reduce_conv.\1"),
    (_DEPTH + r"camera_norm\.(.*)", _REF_DEPTH + r"bn.\1"),
    (_DEPTH + r"(context|depth)_gate\.mlp\.0\.(.*)", _REF_DEPTH + r"\1_mlp.fc1.\2"),
    (_DEPTH + r"(context|depth)_gate\.mlp\.3\.(.*)", _REF_DEPTH + r"\1_mlp.fc2.\2"),
    (_DEPTH + r"(context|depth)_gate\.reduce\.(.*)", _REF_DEPTH + r"\1_se.conv_reduce.\2"),
    (_DEPTH + r"(context|depth)_gate\.expand\.(.*)", _REF_DEPTH + r"\1_se.conv_expand.\2"),
    (_DEPTH + r"context\.(.*)", _REF_DEPTH + r"context_conv.\1"),
    (_DEPTH + r"depth\.3\.branches\.(\d)\.0\.(.*)", _REF_DEPTH + r"depth_conv.3.aspp<\1>.atrous_conv.\2"),
    (_DEPTH + r"depth\.3\.branches\.(\d)\.1\.(.*)", _REF_DEPTH + r"depth_conv.3.aspp<\1>.bn.\2"),
    (_DEPTH + r"depth\.3\.global_branch\.(.*)", _REF_DEPTH + r"depth_conv.3.global_avg_pool.\1"),
    (_DEPTH + r"depth\.3\.fuse\.0\.(.*)", _REF_DEPTH + r"depth_conv.3.conv1.\1"),
    (_DEPTH + r"depth\.3\.fuse\.1\.(.*)", _REF_DEPTH + r"depth_conv.3.bn1.\1"),
    (_DEPTH + r"depth\.4\.offset\.(.*)", _REF_DEPTH + r"depth_conv.4.conv_offset.\1"),
    (_DEPTH + r"depth\.(.*)", _REF_DEPTH + r"depth_conv.\1"),
    (r"(\w+)_stream\.encoder\.stem\.(.*)", r"<\1>_encoder_backbone.input_proj.\2"),
    (r"(\w+)_stream\.encoder\.stages\.(\d)\.(\d)\.conv([12])\.0\.(.*)",
     r"<\1>_encoder_backbone.layers.\2.\3.conv\4.\5"),
    (r"(\w+)_stream\.encoder\.stages\.(\d)\.(\d)\.conv([12])\.1\.(.*)", r"<\1>_encoder_backbone.layers.\2.\3.bn\4.\5"),
    (r"(\w+)_stream\.encoder\.stages\.(\d)\.(\d)\.shortcut\.(.*)", r"<\1>_encoder_backbone.layers.\2.\3.downsample.\4"),
    (r"(\w+)_stream\.predictor\.scales\.(\d)\.(\d)\.body\.(.*)", r"<\1>_predictor.predictor.\2.\3.layers.\4"),
    (r"(\w+)_stream\.predictor\.scales\.(\d)\.(\d)\.shortcut\.0\.(.*)",
     r"<\1>_predictor.predictor.\2.\3.projection.conv_skip_proj.\4"),
    (r"(\w+)_stream\.predictor\.scales\.(\d)\.(\d)\.shortcut\.1\.(.*)",
     r"<\1>_predictor.predictor.\2.\3.projection.bn_skip_proj.\4"),
    (r"(\w+)_stream\.decoder\.lateral\.(\d)\.0\.(.*)", r"<\1>_encoder_neck.lateral_convs.\2.0.conv.\3"),
    (r"(\w+)_stream\.decoder\.lateral\.(\d)\.1\.(.*)", r"<\1>_encoder_neck.lateral_convs.\2.0.bn.\3"),
    (r"(\w+)_stream\.decoder\.output\.(\d)\.0\.(.*)", r"<\1>_encoder_neck.fpn_convs.\2.0.conv.\3"),
    (r"(\w+)_stream\.decoder\.output\.(\d)\.1\.(.*)", r"<\1>_encoder_neck.fpn_convs.\2.0.bn.\3"),
    (r"(\w+)_head\.scale_convs\.(.*)", r"<\1-head>.occ_convs.\2"),
    (r"(\w+)_head\.scale_weights\.0\.([01])\.(.*)", r"<\1-head>.voxel_soft_weights.\2.\3"),
    (r"(\w+)_head\.scale_weights\.1\.(.*)", r"<\1-head>.voxel_soft_weights.3.\2"),
    (r"(\w+)_head\.hidden\.(.*)", r"<\1-head>.occ_pred_conv.\2"),
    (r"occupancy_head\.out\.(.*)", r"pts_bbox_head.occ_pred_conv.3.\1"),
    (r"flow_head\.out\.(.*)", r"flow_head.last_conv.\1"),
]
_COMPILED = [(re.compile(f"^{pattern}$"), replacement) for pattern, replacement in _RULES]
_NAMES = {"<occupancy>": "occ", "<flow>": "flow", "<occupancy-head>": "pts_bbox_head", "<flow-head>": "flow_head"}


class KeyMapError(ValueError):
    """A state dict does not fit the model: names the missing and unexpected keys."""


def reference_key(key: str) -> str:
    """The reference's name of our parameter or buffer ``key`` (ValueError if it has none)."""
    for pattern, replacement in _COMPILED:
        if pattern.match(key):
            name = pattern.sub(replacement, key)
            name = re.sub(r"aspp<(\d)>", lambda m: f"aspp{int(m.group(1)) + 1}", name)
            for placeholder, value in _NAMES.items():
                name = name.replace(placeholder, value)
            return name
    raise ValueError(f"no reference name for {key!r}")


def _listed(keys: list[str], limit: int = 5) -> str:
    more = f" (+{len(keys) - limit} more)" if len(keys) > limit else ""
    return ", ".join(keys[:limit]) + more


def map_state(theirs: dict[str, torch.Tensor], ours: dict[str, torch.Tensor], key_name,
              source: str) -> dict[str, torch.Tensor]:
    """``theirs`` (a state dict under another code base's names) -> ours, keyed and shaped as
    ``ours`` (a state dict of our model, e.g. on the meta device); ``key_name(our key)`` gives
    their name. Every one of our keys must be found with its shape and every one of theirs used
    (or be one of ``REFERENCE_CONSTANTS``); otherwise ``KeyMapError`` names the missing,
    unexpected or misshapen tensors in one line. Floating tensors come back in ``ours``' dtype."""
    names = {key: key_name(key) for key in ours}
    missing = [f"{name} (ours {key})" for key, name in names.items() if name not in theirs]
    used = set(names.values())
    unexpected = [key for key in theirs if key not in used and not REFERENCE_CONSTANTS.match(key)]
    if missing or unexpected:
        raise KeyMapError(f"{source}: does not fit the model: missing {len(missing)} key(s) [{_listed(missing)}], "
                          f"unexpected {len(unexpected)} [{_listed(unexpected)}]")
    wrong = [f"{names[key]} {tuple(theirs[names[key]].shape)} vs {tuple(value.shape)}" for key, value in ours.items()
             if tuple(theirs[names[key]].shape) != tuple(value.shape)]
    if wrong:
        raise KeyMapError(f"{source}: {len(wrong)} tensor(s) of another shape than the model's: {_listed(wrong)}")
    state = {}
    for key, name in names.items():
        value = theirs[name]
        state[key] = value.to(ours[key].dtype) if value.is_floating_point() and ours[key].is_floating_point() else value
    return state


def from_reference_state(reference: dict[str, torch.Tensor], ours: dict[str, torch.Tensor],
                         source: str = "reference state dict") -> dict[str, torch.Tensor]:
    """A reference state dict -> ours (``map_state`` with ``reference_key``)."""
    return map_state(reference, ours, reference_key, source)


def to_reference_state(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Our state dict under the reference's names (the constants it also stores not included)."""
    return {reference_key(key): value for key, value in state.items()}
