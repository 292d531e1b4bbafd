"""The reference's OCFNet (github haomo-ai/Cam4DOcc, ``projects/occ_plugin/occupancy``), built on the
CPU from its own sources, read at run time from bare git mirrors and executed in memory: nothing of
it is copied into this repository.

``CAM4DOCC_MIRRORS`` names a folder laid out as ``<owner>+<name>/repo`` (bare git mirrors) plus
mmdetection's pure-Python wheel:

    haomo-ai+Cam4DOcc/repo              the reference (its HEAD)
    open-mmlab+mmcv/repo                tag v1.4.0: Registry, the conv / norm / upsample builders,
                                        ConvModule, BaseModule, auto_fp16 / force_fp32, DCN
    open-mmlab+mmdetection3d/repo       tag v0.17.1: its model registries, SECONDFPN
    mmdet-2.14.0-py3-none-any.whl       ResNet, ResLayer, BasicBlock, its registries (read as a zip)

What runs is theirs, file for file, with these replacements (the rest of their packages is not
imported, so their compiled extensions, CUDA and third-party dependencies are never needed):
- each package's ``__init__`` is replaced by one that imports only the modules the model needs
  (theirs import every extension, dataset and hook of the project);
- ``occ_pool`` (a CUDA kernel) by its exact scatter-add (``occ_pool_scatter_add``);
- ``SyncBN`` by BatchNorm over any number of dimensions (``BatchNormAnyDim``): one process has no
  group to synchronise with, and the statistics of one process are BatchNorm's;
- the DCN's compiled kernel by ``torchvision.ops.deform_conv2d`` (mmcv's ``DeformConv2dPack``
  module itself runs: its offset conv, weight and layout are mmcv's);
- ``mmdet3d.models.detectors.CenterPoint`` (OCFNet's base through BEVDet) by ``DetectorBase``: it
  only builds the image backbone, neck and head from their configs, as MVXTwoStageDetector does;
  the point-cloud branches it would build are not in the OCFNet config;
- ``mmdet.core.reduce_mean`` and ``mmseg``'s segmentor registry: imported by the modules, never
  called by the model.
"""

from __future__ import annotations

import functools
import importlib.abc
import importlib.util
import linecache
import os
import subprocess
import sys
import types
import zipfile
from pathlib import Path

import torch
import torch.nn as nn

MIRRORS_VARIABLE = "CAM4DOCC_MIRRORS"
REFERENCE = "haomo-ai+Cam4DOcc"
MMCV, MMCV_TAG = "open-mmlab+mmcv", "v1.4.0"
MMDET3D, MMDET3D_TAG = "open-mmlab+mmdetection3d", "v0.17.1"
MMDET_WHEEL = "mmdet-2.14.0-py3-none-any.whl"
CONFIG_V11 = "projects/configs/baselines/OCFNet_in_Cam4DOcc_V1.1.py"
CONFIG_V12 = "projects/configs/baselines/OCFNet_in_Cam4DOcc_V1.2.py"  # use_separate_classes: 9 classes


# --------------------------------------------------------------------------- where the sources are
def mirrors_root() -> Path | None:
    value = os.environ.get(MIRRORS_VARIABLE)
    return Path(value) if value else None


def missing_mirrors() -> str | None:
    """Why the harness cannot run (None when it can)."""
    root = mirrors_root()
    if root is None:
        return f"set {MIRRORS_VARIABLE} to a folder of bare mirrors (<owner>+<name>/repo) and {MMDET_WHEEL}"
    wanted = [root / name / "repo" for name in (REFERENCE, MMCV, MMDET3D)] + [root / MMDET_WHEEL]
    absent = [str(path) for path in wanted if not path.exists()]
    return f"{MIRRORS_VARIABLE}: missing {', '.join(absent)}" if absent else None


class GitTree:
    """The files of one revision of a bare git mirror."""

    def __init__(self, git_dir: Path, revision: str = "HEAD"):
        self.git_dir, self.revision = git_dir, revision
        listing = self._git("ls-tree", "-r", "--name-only", revision)
        self.paths = set(listing.splitlines())
        self.commit = self._git("rev-parse", revision).strip()

    def _git(self, *args: str) -> str:
        done = subprocess.run(["git", f"--git-dir={self.git_dir}", *args], capture_output=True, text=True)
        if done.returncode:
            raise RuntimeError(f"{self.git_dir}: git {' '.join(args)} failed: {done.stderr.strip()}")
        return done.stdout

    def read(self, path: str) -> str:
        return self._git("show", f"{self.revision}:{path}")


class WheelTree:
    """The files of a wheel, read as a zip (never installed)."""

    def __init__(self, wheel: Path):
        self.zip = zipfile.ZipFile(wheel)
        self.paths = set(self.zip.namelist())
        self.commit = wheel.name

    def read(self, path: str) -> str:
        return self.zip.read(path).decode()


# --------------------------------------------------------------------------- replacements
class BatchNormAnyDim(nn.modules.batchnorm._BatchNorm):
    """``SyncBN`` on one process: BatchNorm over any input rank (``B x C x ...``)."""

    _abbr_ = "bn"  # mmcv names the layer "bn" as it does SyncBatchNorm: state-dict keys unchanged

    def _check_input_dim(self, input):  # noqa: A002  (torch's signature)
        if input.dim() < 2:
            raise ValueError(f"expected at least 2D input (got {input.dim()}D input)")


def occ_pool_scatter_add(feats, coords, batch_size, nz, nx, ny):
    """The reference's ``occ_pool`` without its CUDA kernel: features ``N x C`` of points with voxel
    ``coords`` ``N x 4`` (x, y, z, batch index; all inside the grid) summed per voxel ->
    ``B x C x Z x X x Y``, as the kernel's output permuted by ``occ_pool``."""
    batch_size, nz, nx, ny = (int(v) for v in (batch_size, nz, nx, ny))
    coords = coords.long()
    flat = ((coords[:, 3] * nz + coords[:, 2]) * nx + coords[:, 0]) * ny + coords[:, 1]
    out = feats.new_zeros(batch_size * nz * nx * ny, feats.shape[1]).index_add(0, flat, feats)
    return out.view(batch_size, nz, nx, ny, -1).permute(0, 4, 1, 2, 3).contiguous()


def deform_conv2d_torchvision(x, offset, weight, stride, padding, dilation, groups, deform_groups,
                              bias=False, im2col_step=32):
    """mmcv's ``deform_conv2d`` (module-level function of ``mmcv.ops.deform_conv``) by torchvision's op:
    the same offset layout ((dy, dx) per kernel tap, taps row-major, ``deform_groups`` blocks);
    ``groups`` follows from the weight's shape, ``deform_groups`` from the offset's."""
    from torchvision.ops import deform_conv2d

    return deform_conv2d(x, offset, weight, stride=stride, padding=padding, dilation=dilation)


def _reduce_mean(tensor):
    raise NotImplementedError("mmdet.core.reduce_mean: not part of the model's forward")


#: The packages whose ``__init__`` is replaced: name -> source (imports of the modules the model needs).
PACKAGE_INITS = {
    "mmcv": "",
    "mmcv.utils": (
        "from .misc import *\nfrom .registry import Registry, build_from_cfg\n"
        "from .parrots_wrapper import TORCH_VERSION, SyncBatchNorm, _BatchNorm, _InstanceNorm, _ConvNd\n"
        "from .logging import get_logger, print_log\nfrom .version_utils import digit_version\n"
    ),
    "mmcv.runner": (
        "from .base_module import BaseModule, Sequential, ModuleList\n"
        "from .fp16_utils import auto_fp16, force_fp32\nfrom .dist_utils import get_dist_info, master_only\n"
    ),
    "mmcv.cnn": (
        "from .bricks.registry import *\nfrom .bricks.conv import build_conv_layer\n"
        "from .bricks.norm import build_norm_layer, is_norm\nfrom .bricks.upsample import build_upsample_layer\n"
        "from .bricks.activation import build_activation_layer\nfrom .bricks.padding import build_padding_layer\n"
        "from .bricks.plugin import build_plugin_layer\nfrom .bricks.conv_module import ConvModule\n"
        "from .bricks import wrappers\nfrom .builder import MODELS, build_model_from_cfg\n"
        "from .utils.weight_init import *\n"
    ),
    "mmcv.cnn.bricks": "",
    "mmcv.cnn.utils": "from .weight_init import *\n",
    "mmcv.ops": "from .deform_conv import DeformConv2d, DeformConv2dPack\n",
    "mmdet": "",
    "mmdet.models": (
        "from .builder import BACKBONES, NECKS, HEADS, DETECTORS, LOSSES, SHARED_HEADS, ROI_EXTRACTORS\n"
        "from .builder import build_backbone, build_neck, build_head\nfrom .backbones.resnet import ResNet\n"
    ),
    "mmdet.models.backbones": "",
    "mmdet.models.utils": "from .res_layer import ResLayer\n",
    "mmdet3d": "",
    "mmdet3d.models": "from . import builder\nfrom .necks.second_fpn import SECONDFPN\n",
    "mmdet3d.models.necks": "",
    "projects": "",
    "projects.occ_plugin": "",
    "projects.occ_plugin.utils": "",
    "projects.occ_plugin.occupancy": (
        "from . import backbones, necks, image2bev, dense_heads, detectors\n"
    ),
}


class DetectorBase(nn.Module):
    """Stands in for mmdet3d's CenterPoint (-> MVXTwoStageDetector): builds ``img_backbone``,
    ``img_neck`` and ``pts_bbox_head`` from their configs, as that class does; nothing else of it
    is reached by OCFNet."""

    def __init__(self, img_backbone=None, img_neck=None, pts_bbox_head=None, train_cfg=None, test_cfg=None,
                 pretrained=None, init_cfg=None, **unused):
        super().__init__()
        from mmdet3d.models import builder

        if unused:
            raise TypeError(f"DetectorBase: unexpected options {sorted(unused)}")
        self.train_cfg, self.test_cfg = train_cfg, test_cfg
        if img_backbone:
            self.img_backbone = builder.build_backbone(img_backbone)
        if img_neck:
            self.img_neck = builder.build_neck(img_neck)
        if pts_bbox_head:
            pts_bbox_head.update(train_cfg=None, test_cfg=None)
            self.pts_bbox_head = builder.build_head(pts_bbox_head)

    @property
    def with_img_neck(self):
        return getattr(self, "img_neck", None) is not None

    @property
    def with_pts_bbox(self):
        return getattr(self, "pts_bbox_head", None) is not None


def _stub_modules() -> dict[str, object]:
    """Modules that are not read from a mirror: name -> attributes (or a function giving them,
    called when the module is first imported)."""

    def segmentor_registry():
        from mmcv.utils import Registry

        return {"SEGMENTORS": Registry("segmentor")}

    def extension_function(name):
        if name.startswith("__"):
            raise AttributeError(name)

        def missing(*args, **kwargs):
            raise NotImplementedError(f"mmcv._ext.{name}: compiled mmcv is not used (the DCN runs torchvision's op)")

        return missing

    return {
        "mmcv._ext": {"__getattr__": extension_function},
        "mmdet.core": {"reduce_mean": _reduce_mean},
        "mmseg": {},
        "mmseg.models": {},
        "mmseg.models.builder": segmentor_registry,
        "mmdet3d.models.detectors": {"CenterPoint": DetectorBase},
        "projects.occ_plugin.ops": {},
        "projects.occ_plugin.ops.occ_pooling": {"occ_pool": occ_pool_scatter_add},
    }


class MirrorImporter(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Serves ``mmcv``, ``mmdet``, ``mmdet3d``, ``mmseg`` and ``projects`` from the mirrors:
    a module ``a.b`` is ``a/b.py`` or ``a/b/__init__.py`` of its tree, unless ``PACKAGE_INITS`` or
    ``stubs`` replace it."""

    def __init__(self, trees: dict[str, object], stubs: dict[str, dict]):
        self.trees, self.stubs = trees, stubs

    def _source(self, name: str) -> tuple[str, str, bool] | None:
        """(path, source, is_package) of module ``name``."""
        top = name.split(".")[0]
        tree = self.trees.get(top)
        if tree is None:
            return None
        path = name.replace(".", "/")
        if name in PACKAGE_INITS:
            return f"{path}/__init__.py", PACKAGE_INITS[name], True
        if f"{path}.py" in tree.paths:
            return f"{path}.py", tree.read(f"{path}.py"), False
        if f"{path}/__init__.py" in tree.paths:
            return f"{path}/__init__.py", tree.read(f"{path}/__init__.py"), True
        return None

    def find_spec(self, name, path=None, target=None):
        if name in self.stubs:
            return importlib.util.spec_from_loader(name, self, is_package=True)
        found = self._source(name)
        if found is None:
            return None
        spec = importlib.util.spec_from_loader(name, self, origin=f"mirror:{found[0]}", is_package=found[2])
        spec.has_location = False
        return spec

    def create_module(self, spec):
        return None

    def exec_module(self, module):
        name = module.__name__
        if name in self.stubs:
            attributes = self.stubs[name]
            module.__dict__.update(attributes() if callable(attributes) else attributes)
            module.__file__, module.__path__ = f"harness-stub:{name}", []
            return
        path, source, is_package = self._source(name)
        filename = f"mirror:{self.trees[name.split('.')[0]].commit[:12]}:{path}"
        module.__file__ = filename
        if is_package:
            module.__path__ = []
        linecache.cache[filename] = (len(source), None, source.splitlines(True), filename)
        exec(compile(source, filename, "exec"), module.__dict__)


# --------------------------------------------------------------------------- loading
@functools.lru_cache(maxsize=None)
def load_reference() -> types.SimpleNamespace:
    """Import the reference's model code from the mirrors (once per process). Returns its
    ``OCFNet`` class, the ``DETECTORS`` registry, the mirrors' revisions and the V1.1 config text."""
    reason = missing_mirrors()
    if reason:
        raise RuntimeError(reason)
    root = mirrors_root()
    trees = {
        "mmcv": GitTree(root / MMCV / "repo", MMCV_TAG),
        "mmdet": WheelTree(root / MMDET_WHEEL),
        "mmdet3d": GitTree(root / MMDET3D / "repo", MMDET3D_TAG),
        "projects": GitTree(root / REFERENCE / "repo"),
    }
    trees["mmseg"] = trees["mmcv"]  # only its stubbed registry is imported
    sys.meta_path.insert(0, MirrorImporter(trees, _stub_modules()))
    import mmcv.cnn
    import mmcv.ops.deform_conv

    mmcv.ops.deform_conv.deform_conv2d = deform_conv2d_torchvision
    mmcv.cnn.NORM_LAYERS._module_dict["SyncBN"] = BatchNormAnyDim
    import mmdet.models
    import mmdet3d.models  # noqa: F401  (registers SECONDFPN)
    import projects.occ_plugin.occupancy as occupancy

    return types.SimpleNamespace(
        OCFNet=occupancy.detectors.OCFNet, DETECTORS=mmdet.models.DETECTORS,
        commits={top: tree.commit for top, tree in trees.items()},
        config_source=trees["projects"].read(CONFIG_V11), read=trees["projects"].read)


# --------------------------------------------------------------------------- configs and models
#: The tiny variant for forward runs on the CPU: the V1.1 network with small images, few depth bins,
#: a 64 x 64 x 5 grid (1.6 m voxels) and few channels; every module and option as in V1.1.
TINY = {
    "image_size": (64, 96), "fpn_channels": 16, "context_channels": 8, "voxel_step": 1.6,
    "point_cloud_range": (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0),
    "depth_bins": (2.0, 58.0, 4.0), "channels_per_frame": (4, 8, 16, 32), "decoder_channels_per_frame": 8,
}


def reference_config(source: str | None = None, path: str = CONFIG_V11) -> dict:
    """The variables of the config file ``path`` (V1.1 by default; ``model``, ``data_config``,
    ``grid_config``, ...), by executing it (it is plain Python; ``_base_`` is only a list of names
    there); ``source``: its text, if already read."""
    namespace: dict = {}
    if source is None:
        source = load_reference().config_source if path == CONFIG_V11 else load_reference().read(path)
    exec(compile(source, f"mirror:{path}", "exec"), namespace)
    return namespace


def tiny_model_config(config: dict, tiny: dict = TINY) -> dict:
    """The V1.1 ``model`` dict with the sizes of ``tiny`` (see ``TINY``)."""
    import copy

    model = copy.deepcopy(config["model"])
    frames_in, frames_out = config["time_receptive_field"], config["n_future_frames_plus"]
    step, pc = tiny["voxel_step"], list(tiny["point_cloud_range"])
    grid = dict(config["grid_config"], xbound=[pc[0], pc[3], step], ybound=[pc[1], pc[4], step],
                zbound=[pc[2], pc[5], step], dbound=list(tiny["depth_bins"]))
    model["point_cloud_range"] = pc
    c = tiny["channels_per_frame"]
    per_frame_out = tiny["decoder_channels_per_frame"]
    model["img_neck"]["out_channels"] = [tiny["fpn_channels"]] * 4
    model["img_view_transformer"].update(
        grid_config=grid, data_config=dict(config["data_config"], input_size=tiny["image_size"]),
        numC_Trans=tiny["context_channels"], numC_input=4 * tiny["fpn_channels"])
    for stream in ("occ", "flow"):
        model[f"{stream}_encoder_backbone"].update(
            n_input_channels=(tiny["context_channels"] + 6) * frames_in, block_inplanes=[k * frames_in for k in c])
        model[f"{stream}_predictor"]["n_input_channels"] = list(c)
        model[f"{stream}_encoder_neck"].update(in_channels=[k * frames_out for k in c],
                                               out_channels=per_frame_out * frames_out)
    for head in ("pts_bbox_head", "flow_head"):
        model[head]["in_channels"] = [per_frame_out] * 4
    return model


def build_reference_model(model_config: dict) -> nn.Module:
    """The reference's OCFNet built from a ``model`` dict by its registry (no pretrained weights
    are loaded: ``init_weights`` is not called)."""
    import copy

    return load_reference().DETECTORS.build(copy.deepcopy(model_config))


def run_in_double(model: nn.Module) -> nn.Module:
    """The reference model (in place) with float64 weights and features for a check of its
    gradients that float32's rounding does not blur (the first AdamW step is about lr x the sign of
    each gradient: a near-zero one that rounding flips moves its weight by 2 lr). Its geometry stays
    float32, as in its float32 run: the view transformer's frustum and grid bounds, and the camera
    inputs (given float32); only the camera vector its depth net reads is cast to float64."""
    model.double()
    transformer = model.img_view_transformer
    for name in ("frustum", "dx", "bx", "nx"):
        getattr(transformer, name).data = getattr(transformer, name).data.float()
    mlp_input = transformer.get_mlp_input
    transformer.get_mlp_input = lambda *args, **kwargs: mlp_input(*args, **kwargs).double()
    return model


def count_parameters(model: nn.Module) -> dict[str, int]:
    """``trainable``: parameters with ``requires_grad`` (what an optimiser updates);
    ``all``: every ``nn.Parameter``, including the view transformer's constant frustum and grid
    bounds, which the reference stores as frozen parameters."""
    return {"trainable": sum(p.numel() for p in model.parameters() if p.requires_grad),
            "all": sum(p.numel() for p in model.parameters())}


@functools.lru_cache(maxsize=None)
def full_model_parameters(path: str = CONFIG_V11) -> dict[str, int]:
    """``count_parameters`` of the full model of the config ``path`` (V1.1 by default), built on
    the meta device (no memory)."""
    with torch.device("meta"):
        model = build_reference_model(reference_config(path=path)["model"])
    return count_parameters(model)


# --------------------------------------------------------------------------- inputs and outputs
def reference_inputs(batch: dict, num_future: int) -> dict:
    """Our model batch (the ``cam4docc.models`` contract, plus ``labels_past`` / ``flow_past`` /
    ``flow_mask_past`` ``B x 1 x ...`` for t = -1 when given) -> the reference's ``forward_train``
    arguments. Our intrinsics already hold the image resize / crop, so ``post_rots`` is the identity
    and ``post_trans`` zero; rots / trans are ``lidar_from_camera``. ``future_egomotion[:, k]`` is
    frame k+1 <- frame k (k = 0 is t = -Np), identity past the present. ``segmentation`` /
    ``flow`` hold all Np + 1 + Nf frames, 255 where we have none (the reference reads the last
    Nf + 2); flow is 255 off ``flow_mask``."""
    images = batch["images"]
    b, t_in, n = images.shape[:3]
    eye3 = torch.eye(3).expand(b, t_in, n, 3, 3).clone()
    lidar_from_camera = batch["lidar_from_camera"].float()
    img_inputs_seq = (
        images, lidar_from_camera[..., :3, :3].contiguous(), lidar_from_camera[..., :3, 3].contiguous(),
        batch["intrinsics"].float(), eye3, torch.zeros(b, t_in, n, 3),
        torch.zeros(b, t_in, n, *images.shape[-2:]), torch.eye(4).expand(b, t_in, n, 4, 4).clone(),
    )
    present_from_lidar = batch["present_from_lidar"].double()
    frames = t_in + num_future
    egomotion = torch.eye(4, dtype=torch.float64).repeat(b, frames, 1, 1)
    for k in range(t_in - 1):
        egomotion[:, k] = torch.linalg.inv(present_from_lidar[:, k + 1]) @ present_from_lidar[:, k]
    result = {"img_inputs_seq": img_inputs_seq, "future_egomotion": egomotion.float()}
    if "labels" in batch:
        grid = batch["labels"].shape[2:]
        segmentation = torch.full((b, frames, *grid), 255, dtype=torch.long)
        flow = torch.full((b, frames, 3, *grid), 255.0)
        present = t_in - 1
        segmentation[:, present:] = batch["labels"]
        ignored = torch.full_like(batch["flow"], 255.0)
        flow[:, present:] = torch.where(batch["flow_mask"][:, :, None], batch["flow"], ignored)
        if "labels_past" in batch:
            segmentation[:, present - 1] = batch["labels_past"][:, 0]
            mask = batch["flow_mask_past"][:, 0, None]
            flow[:, present - 1] = torch.where(mask, batch["flow_past"][:, 0], ignored[:, 0])
        result.update(segmentation=segmentation, flow=flow)
    return result


def reference_outputs(model: nn.Module, inputs: dict) -> dict[str, torch.Tensor]:
    """The reference model's forward (``extract_feat`` -> both heads, as its ``forward_train`` and
    ``simple_test`` call them): ``occupancy_logits`` ``B x F x C x X' x Y' x Z'`` and ``flow``
    ``B x F x 3 x X' x Y' x Z'`` for its F = ``n_future_frames_plus`` frames t = -1..Nf, and
    ``depth`` (the depth distribution, ``B T_in x N x D x h x w``)."""
    frames = model.n_future_frames_plus
    voxel_feats, flow_feats, img_feats, depth = model.extract_feat(
        img_inputs_seq=inputs["img_inputs_seq"], img_metas=None, future_egomotion=inputs["future_egomotion"].clone())

    def per_frame(levels):
        return [x.view(x.shape[0] * frames, x.shape[1] // frames, *x.shape[2:]) for x in levels]

    occupancy = model.pts_bbox_head(voxel_feats=per_frame(voxel_feats))["output_voxels"][0]
    flow = model.flow_head(voxel_feats=per_frame(flow_feats))["output_voxels"][0]
    batch = occupancy.shape[0] // frames
    return {"occupancy_logits": occupancy.view(batch, frames, *occupancy.shape[1:]),
            "flow": flow.view(batch, frames, *flow.shape[1:]), "depth": depth}


def reference_losses(model: nn.Module, inputs: dict) -> dict[str, torch.Tensor]:
    """The reference's own ``forward_train`` on its own targets: its loss dict (``loss_voxel_ce_c_0``,
    ``loss_flow_l1_c_0``; the depth loss is disabled in its config)."""
    return model.forward_train(img_inputs_seq=inputs["img_inputs_seq"], segmentation=inputs["segmentation"],
                               flow=inputs["flow"], future_egomotion=inputs["future_egomotion"].clone())


def adamw_step(model: nn.Module, compute, gradients: dict | None = None) -> dict[str, float]:
    """One AdamW step (lr 3e-4, weight decay 0.01) of ``model`` on the sum of the loss terms
    ``compute()`` returns (dropout seeded alike for every model: the ASPP's draws the same masks);
    returns the terms as floats and, with ``gradients``, keeps ``gradients[model]`` {name: grad}."""
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3e-4, weight_decay=0.01)
    torch.manual_seed(1)
    losses = compute()
    optimizer.zero_grad()
    sum(losses.values()).backward()
    if gradients is not None:
        gradients[model] = {name: p.grad.clone() for name, p in model.named_parameters() if p.grad is not None}
    optimizer.step()
    return {k: float(v) for k, v in losses.items()}
