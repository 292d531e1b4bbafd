"""Parameter names of OccProphet (github JLChen-C/OccProphet: mmdet / mmdet3d / mmcv modules) <-> ours
(``name: occprophet``): ``occprophet_key(ours)`` and ``from_occprophet_state``, which turns one of
its state dicts (e.g. a released checkpoint's) into one our model loads strictly. The image side,
depth net and heads are named as in the reference's OCFNet (``reference_keys``); inside the
predictors our modules carry its names, but for the three stages (Observer / Forecaster /
Refiner: its ``pre_unet`` / ``pred_module`` / ``post_unet``) and the window attention's wrapper."""

from __future__ import annotations

import re

import torch

from cam4docc.models.reference_keys import map_state, reference_key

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


def from_occprophet_state(theirs: dict[str, torch.Tensor], ours: dict[str, torch.Tensor],
                          source: str = "OccProphet state dict") -> dict[str, torch.Tensor]:
    """One of OccProphet's state dicts -> ours (``reference_keys.map_state`` with
    ``occprophet_key``; its view transformer's constant frustum and grid bounds are not used, its
    fp16 checkpoints' half-precision tensors come back in our dtype)."""
    return map_state(theirs, ours, occprophet_key, source)


def to_occprophet_state(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Our state dict under OccProphet's names (its constant frustum and grid bounds not included)."""
    return {occprophet_key(key): value for key, value in state.items()}
