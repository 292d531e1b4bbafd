"""OccProphet (github JLChen-C/OccProphet, ``projects/occ_plugin/occupancy``, built on the reference's
code base), built on the CPU from its own sources, read at run time from its bare git mirror and
executed in memory: nothing of it is copied into this repository. It runs on the machinery of
``model_harness`` (the mirror importer, the ``occ_pool`` scatter-add, SyncBN as BatchNorm, DCN by
torchvision's op, ``DetectorBase`` for CenterPoint) with, in addition:

- ``CAM4DOCC_MIRRORS`` must also hold ``JLChen-C+OccProphet/repo``;
- its modules live in their own namespace: ``occprophet_modules()`` swaps them into
  ``sys.modules`` (and its importer onto ``sys.meta_path``) for the duration of a ``with`` and
  back out afterwards, so the reference's OCFNet (same package names, same registries) and
  OccProphet load side by side in one process; every call into its code runs inside it;
- package ``__init__``\\ s import, besides the reference's set, mmcv's context block (GCNet), mmcv's
  transformer bricks (``MultiheadAttention``, ``FFN``) and mmdet's ``make_divisible``;
- ``timm.layers`` (``DropPath``, ``to_2tuple``, ``trunc_normal_``, imported by its attention code)
  by torch equivalents: DropPath runs at probability 0 only (its configs'), ``trunc_normal_`` is
  torch's (initial values only: every test loads the same weights into both models);
- ``mmdet3d.utils.get_root_logger`` by a ``logging`` logger, mmcv's ``ConfigDict`` (read by
  transformer layers it does not build) by ``dict``, and mmcv's multi-scale deformable attention
  (a CUDA op it does not use) absent;
- the ``time.sleep(3)`` at the end of its detector's ``__init__`` does not wait.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import logging
import sys
import types

import torch
from torch import nn

from reference import model_harness as base

OCCPROPHET = "JLChen-C+OccProphet"
CONFIG_TASK1 = "projects/configs/occprophet/OccProphet_4x1_inf-GMO_nuscenes.py"
#: The top-level packages its code imports (swapped as one namespace).
TOPS = ("mmcv", "mmdet", "mmdet3d", "mmseg", "projects", "timm")

PACKAGE_INITS = dict(
    base.PACKAGE_INITS,
    mmcv="from .utils import deprecated_api_warning, build_from_cfg\nConfigDict = dict\n",
    **{
        "mmcv.cnn": base.PACKAGE_INITS["mmcv.cnn"] + "from .bricks.wrappers import Linear\n"
                                                      "from .bricks.context_block import ContextBlock\n",
        "mmcv.cnn.bricks": "from .conv_module import ConvModule\nfrom .norm import build_norm_layer\n",
        "mmdet.models.utils": "from .res_layer import ResLayer\nfrom .make_divisible import make_divisible\n",
        "projects.occ_plugin.occupancy.detectors": "from .occprophet import OccProphet\n",
    },
)


def missing_mirrors() -> str | None:
    """Why this harness cannot run (None when it can)."""
    reason = base.missing_mirrors()
    if reason:
        return reason
    path = base.mirrors_root() / OCCPROPHET / "repo"
    return None if path.exists() else f"{base.MIRRORS_VARIABLE}: missing {path}"


class _DropPath(nn.Identity):
    def __init__(self, drop_prob: float = 0.0):
        if drop_prob:
            raise NotImplementedError("timm.layers.DropPath stand-in: only drop_prob=0 (OccProphet's configs)")
        super().__init__()


def _to_2tuple(x):
    return tuple(x) if isinstance(x, (tuple, list)) else (x, x)


class OccProphetImporter(base.MirrorImporter):
    """``base.MirrorImporter`` with this harness's package ``__init__``\\ s."""

    def _source(self, name: str):
        if name in PACKAGE_INITS and name.split(".")[0] in self.trees:
            return f"{name.replace('.', '/')}/__init__.py", PACKAGE_INITS[name], True
        return super()._source(name)


def _stubs() -> dict:
    stubs = base._stub_modules()
    stubs.update({
        "timm": {},
        "timm.layers": {"DropPath": _DropPath, "to_2tuple": _to_2tuple, "trunc_normal_": nn.init.trunc_normal_},
        "mmdet3d.utils": {"get_root_logger": lambda name="mmdet3d", **kwargs: logging.getLogger(name)},
        "mmcv.ops.multi_scale_deform_attn": {},
    })
    return stubs


@functools.lru_cache(maxsize=None)
def _namespace() -> tuple[OccProphetImporter, dict]:
    reason = missing_mirrors()
    if reason:
        raise RuntimeError(reason)
    root = base.mirrors_root()
    trees = {
        "mmcv": base.GitTree(root / base.MMCV / "repo", base.MMCV_TAG),
        "mmdet": base.WheelTree(root / base.MMDET_WHEEL),
        "mmdet3d": base.GitTree(root / base.MMDET3D / "repo", base.MMDET3D_TAG),
        "projects": base.GitTree(root / OCCPROPHET / "repo"),
    }
    trees["mmseg"] = trees["mmcv"]
    return OccProphetImporter(trees, _stubs()), {}


def _ours(name: str) -> bool:
    return name.split(".")[0] in TOPS


@contextlib.contextmanager
def occprophet_modules():
    """Within: ``mmcv``, ``mmdet``, ``mmdet3d``, ``projects`` ... are OccProphet's (loaded on first
    use); outside, whatever they were before (e.g. the reference's, ``model_harness``)."""
    importer, saved = _namespace()
    previous = {name: sys.modules.pop(name) for name in list(sys.modules) if _ours(name)}
    sys.modules.update(saved)
    sys.meta_path.insert(0, importer)
    try:
        yield
    finally:
        sys.meta_path.remove(importer)
        saved.clear()
        saved.update({name: sys.modules.pop(name) for name in list(sys.modules) if _ours(name)})
        sys.modules.update(previous)


@functools.lru_cache(maxsize=None)
def load_occprophet() -> types.SimpleNamespace:
    """Import OccProphet's model code (once per process): its ``OccProphet`` class, the
    ``DETECTORS`` registry, the mirror's revision and a reader of its files."""
    with occprophet_modules():
        import mmcv.cnn
        import mmcv.ops.deform_conv

        mmcv.ops.deform_conv.deform_conv2d = base.deform_conv2d_torchvision
        mmcv.cnn.NORM_LAYERS._module_dict["SyncBN"] = base.BatchNormAnyDim
        import mmdet.models
        import mmdet3d.models  # noqa: F401
        import projects.occ_plugin.occupancy as occupancy
        import projects.occ_plugin.occupancy.detectors.occprophet as detector

        detector.time = types.SimpleNamespace(time=detector.time.time, sleep=lambda seconds: None)
        tree = _namespace()[0].trees["projects"]
        return types.SimpleNamespace(OccProphet=occupancy.detectors.OccProphet, DETECTORS=mmdet.models.DETECTORS,
                                     commit=tree.commit, read=tree.read)


def occprophet_config(path: str = CONFIG_TASK1) -> dict:
    """The variables of its config file ``path`` (task 1 on nuScenes by default)."""
    namespace: dict = {}
    exec(compile(load_occprophet().read(path), f"mirror:{path}", "exec"), namespace)
    return namespace


#: The tiny variant for CPU runs: the task-1 network with small images, few depth bins and channels.
TINY = dict(base.TINY, embed_channels=8, channels_per_head=8)


def tiny_model_config(config: dict, tiny: dict = TINY) -> dict:
    """Its ``model`` dict with the sizes of ``tiny`` (every module and option as its config)."""
    model = copy.deepcopy(config["model"])
    step, pc = tiny["voxel_step"], list(tiny["point_cloud_range"])
    grid = dict(config["grid_config"], xbound=[pc[0], pc[3], step], ybound=[pc[1], pc[4], step],
                zbound=[pc[2], pc[5], step], dbound=list(tiny["depth_bins"]))
    model["point_cloud_range"] = pc
    model["img_neck"]["out_channels"] = [tiny["fpn_channels"]] * 4
    model["img_view_transformer"].update(
        grid_config=grid, data_config=dict(config["data_config"], input_size=tiny["image_size"]),
        numC_Trans=tiny["context_channels"], numC_input=4 * tiny["fpn_channels"])
    c, per_head = tiny["embed_channels"], tiny["channels_per_head"]
    for stream in ("occ_predictor", "flow_predictor"):
        predictor = model[stream]
        predictor["pre_unet"].update(in_channels=tiny["context_channels"] + 6, embed_dims=c)
        predictor["post_unet"].update(in_channels=c, embed_dims=c)
        for unet in (predictor["pre_unet"], predictor["post_unet"]):
            for level, fusion in zip((8, 4, 2), unet["upsample_plugin_layers"]):
                fusion.update(embed_dims=level * c, num_heads=max(1, level * c // per_head))
        predictor["pred_module"].update(in_channels=c, num_heads=max(1, c // per_head))
    for head in ("pts_bbox_head", "flow_head"):
        model[head]["in_channels"] = [c]
    return model


def build_occprophet(model_config: dict) -> nn.Module:
    """Its model built from a ``model`` dict by its registry (``init_weights`` not called)."""
    with occprophet_modules():
        return load_occprophet().DETECTORS.build(copy.deepcopy(model_config))


@functools.lru_cache(maxsize=None)
def full_model_parameters(path: str = CONFIG_TASK1) -> dict[str, int]:
    """``base.count_parameters`` of its full model, built on the meta device."""
    config = occprophet_config(path)["model"]
    with torch.device("meta"):
        model = build_occprophet(config)
    return base.count_parameters(model)


def occprophet_outputs(model: nn.Module, inputs: dict) -> dict[str, torch.Tensor]:
    """Its forward (``extract_feat`` -> both heads, as its ``simple_test``): ``occupancy_logits``
    and ``flow`` ``B x F x ... x X' x Y' x Z'`` for its F = ``n_future_frames_plus`` frames
    t = -1..Nf, and the past volumes as its warp left them (``warped_past``, ``B x (T_in - 1) x C
    x X' x Y' x Z'``, recorded from its ``cumulative_warp_occ``)."""
    frames = model.n_future_frames_plus
    recorded = {}
    warp = model.cumulative_warp_occ

    def recording_warp(*args, **kwargs):
        out = warp(*args, **kwargs)
        recorded["warped_past"] = out[:, :-1].detach().clone()
        return out

    model.cumulative_warp_occ = recording_warp
    try:
        with occprophet_modules():
            _, voxel_feats, _, flow_feats, _, _ = model.extract_feat(
                img_inputs_seq=inputs["img_inputs_seq"], img_metas=None,
                future_egomotion=inputs["future_egomotion"].clone())

            def per_frame(levels):
                return [x.view(x.shape[0] * frames, x.shape[1] // frames, *x.shape[2:]) for x in levels]

            occupancy = model.pts_bbox_head(voxel_feats=per_frame(voxel_feats))["output_voxels"][0]
            flow = model.flow_head(voxel_feats=per_frame(flow_feats))["output_voxels"][0]
    finally:
        del model.cumulative_warp_occ
    batch = occupancy.shape[0] // frames
    return {"occupancy_logits": occupancy.view(batch, frames, *occupancy.shape[1:]),
            "flow": flow.view(batch, frames, *flow.shape[1:]), **recorded}


def occprophet_losses(model: nn.Module, inputs: dict) -> dict[str, torch.Tensor]:
    """Its own ``forward_train`` on its own targets (task 1: ``segmentation`` is its ``gt_occ``):
    ``loss_voxel_ce_c_0``, ``loss_flow_l1_c_0`` (its depth loss is disabled in its configs)."""
    with occprophet_modules():
        return base.reference_losses(model, inputs)
