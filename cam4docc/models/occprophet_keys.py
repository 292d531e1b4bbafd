"""Parameter names of OccProphet (github JLChen-C/OccProphet: mmdet / mmdet3d / mmcv modules) <-> ours
(``name: occprophet``): ``occprophet_key(ours)`` and ``from_occprophet_state``, which turns one of
its state dicts (e.g. a released checkpoint's) into one our model loads strictly. The image side,
depth net and heads are named as in the reference's OCFNet (``reference_keys``); inside the
predictors our modules carry its names, but for the three stages (Observer / Forecaster /
Refiner: its ``pre_unet`` / ``pred_module`` / ``post_unet``) and the window attention's wrapper."""

from __future__ import annotations

import re

import torch

from cam4docc.models.reference_keys import REFERENCE_CONSTANTS, KeyMapError, reference_key

_STAGES = {"observer": "pre_unet", "forecaster": "pred_module", "refiner": "post_unet"}
_PREDICTOR = re.compile(r"^(occupancy|flow)_predictor\.(observer|forecaster|refiner)\.(.*)$")


def occprophet_key(key: str) -> str:
    """OccProphet's name of our parameter or buffer ``key`` (ValueError if it has none)."""
    match = _PREDICTOR.match(key)
    if match is None:
        return reference_key(key)
    stream, stage, rest = match.groups()
    rest = re.sub(r"(^|\.)bev_branch\.", r"\1bev_branch.w_msa.", rest)
    return f"{'occ' if stream == 'occupancy' else 'flow'}_predictor.{_STAGES[stage]}.{rest}"


def _listed(keys: list[str], limit: int = 5) -> str:
    more = f" (+{len(keys) - limit} more)" if len(keys) > limit else ""
    return ", ".join(keys[:limit]) + more


def from_occprophet_state(theirs: dict[str, torch.Tensor], ours: dict[str, torch.Tensor],
                          source: str = "OccProphet state dict") -> dict[str, torch.Tensor]:
    """One of OccProphet's state dicts -> ours, keyed and shaped as ``ours`` (a state dict of our
    model, e.g. on the meta device). Every one of our keys must be found with its shape and every
    one of its keys used (its view transformer's constant frustum and grid bounds excepted);
    otherwise ``KeyMapError`` names the missing, unexpected or misshapen tensors in one line.
    Floating tensors come back in ``ours``' dtype (its fp16 checkpoints hold half-precision convs)."""
    names = {key: occprophet_key(key) for key in ours}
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


def to_occprophet_state(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Our state dict under OccProphet's names (its constant frustum and grid bounds not included)."""
    return {occprophet_key(key): value for key, value in state.items()}
