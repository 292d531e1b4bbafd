"""PowerBEV's own code (github EdwardLeeLPZ/PowerBEV, its HEAD) and the reference's PowerBEV-3D
lifting (github haomo-ai/Cam4DOcc, ``other_baselines/lifted_2d/eval_lifted_2d.py``), run on the CPU
from bare git mirrors in memory: nothing of them is copied into this repository.

``CAM4DOCC_MIRRORS`` names a folder of ``<owner>+<name>/repo`` bare mirrors (see
``model_harness``). PowerBEV's modules are served from its tree (``powerbev.*``, namespace
packages); what they import runs as installed (torch, torchvision, ``efficientnet-pytorch``,
pyquaternion, scipy), with these replacements:
- ``fvcore.common.config.CfgNode`` (yacs) by ``AttributeConfig``, a dict with attribute access
  and the merges ``powerbev/config.py`` calls: its own ``get_cfg`` then builds the config;
- ``EfficientNet.from_pretrained`` by ``from_name`` (the same network, no download; the weights
  are set by the tests);
- in ``float64_cell_sums`` only: its BEV cell sums in float64 (a precision change, for the
  training-mode check);
- ``pytorch_lightning``, ``thop`` and ``pytorch_lightning.metrics`` (imported by its trainer
  module, whose ``calculate_loss`` the tests call as a plain function): classes and functions that
  are never reached by the model or the loss.
The reference's lifting script is a module-level loop over nuScenes files: ``reference_lifting``
runs its lifting statements (read from the file: the lines between loading one instance map and
building ``pred_segmentation``) on one instance map and one LiDAR calibration.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import importlib.abc
import importlib.util
import linecache
import sys
import types

import torch
from torch import nn

from reference.model_harness import REFERENCE, GitTree, mirrors_root

POWERBEV = "EdwardLeeLPZ+PowerBEV"
LIFTING_SCRIPT = "other_baselines/lifted_2d/eval_lifted_2d.py"


def missing_mirrors() -> str | None:
    """Why the harness cannot run (None when it can)."""
    root = mirrors_root()
    if root is None:
        return "set CAM4DOCC_MIRRORS to a folder of bare mirrors (<owner>+<name>/repo)"
    absent = [str(root / name / "repo") for name in (POWERBEV, REFERENCE) if not (root / name / "repo").exists()]
    if absent:
        return f"CAM4DOCC_MIRRORS: missing {', '.join(absent)}"
    if importlib.util.find_spec("efficientnet_pytorch") is None:
        return "PowerBEV's encoder needs efficientnet-pytorch (pip install efficientnet-pytorch==0.7.1; the test extra)"
    return None


class AttributeConfig(dict):
    """yacs' CfgNode as far as PowerBEV uses it: nested dicts with attribute access."""

    def __init__(self, init_dict=None, key_list=None, new_allowed=False):
        super().__init__()
        for key, value in (init_dict or {}).items():
            self[key] = AttributeConfig(value) if isinstance(value, dict) else value

    def __getattr__(self, name):
        try:
            return self[name]
        except KeyError:
            raise AttributeError(name) from None

    def __setattr__(self, name, value):
        self[name] = value

    def clone(self):
        return copy.deepcopy(self)

    def merge_from_other_cfg(self, other):
        for key, value in other.items():
            if isinstance(value, dict) and isinstance(self.get(key), dict):
                self[key].merge_from_other_cfg(value)
            else:
                self[key] = AttributeConfig(value) if isinstance(value, dict) else value

    def freeze(self):
        pass


def _stubs() -> dict[str, dict]:
    def never(name):
        def call(*args, **kwargs):
            raise NotImplementedError(f"{name}: not reached by PowerBEV's model or loss")
        return call

    return {
        "fvcore": {}, "fvcore.common": {}, "fvcore.common.config": {"CfgNode": AttributeConfig},
        "pytorch_lightning": {"LightningModule": nn.Module},
        "pytorch_lightning.metrics": {}, "pytorch_lightning.metrics.functional": {},
        "pytorch_lightning.metrics.functional.classification": {"stat_scores_multiple_classes": never("stat_scores")},
        "pytorch_lightning.metrics.functional.reduction": {"reduce": never("reduce")},
        "pytorch_lightning.metrics.metric": {"Metric": nn.Module},
        "thop": {"profile": never("thop.profile")},
    }


class PowerBEVImporter(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Serves ``powerbev.*`` from the mirror (folders are packages) and the stubs."""

    def __init__(self, tree: GitTree, stubs: dict[str, dict]):
        self.tree, self.stubs = tree, stubs
        self.folders = {path.rsplit("/", 1)[0] for path in tree.paths if "/" in path}
        self.folders |= {f.rsplit("/", i)[0] for f in list(self.folders) for i in range(1, f.count("/") + 1)}

    def find_spec(self, name, path=None, target=None):
        if name in self.stubs:
            return importlib.util.spec_from_loader(name, self, is_package=True)
        if name.split(".")[0] != "powerbev":
            return None
        file = name.replace(".", "/")
        if f"{file}.py" in self.tree.paths:
            return importlib.util.spec_from_loader(name, self, origin=f"mirror:{file}.py", is_package=False)
        if file in self.folders:
            return importlib.util.spec_from_loader(name, self, is_package=True)
        return None

    def create_module(self, spec):
        return None

    def exec_module(self, module):
        name = module.__name__
        if name in self.stubs:
            module.__dict__.update(self.stubs[name])
            module.__path__ = []
            return
        file = name.replace(".", "/")
        if file in self.folders and f"{file}.py" not in self.tree.paths:
            module.__path__ = []
            return
        source = self.tree.read(f"{file}.py")
        filename = f"mirror:{self.tree.commit[:12]}:{file}.py"
        linecache.cache[filename] = (len(source), None, source.splitlines(True), filename)
        exec(compile(source, filename, "exec"), module.__dict__)


@functools.lru_cache(maxsize=None)
def load_powerbev() -> types.SimpleNamespace:
    """Import PowerBEV's config, model, losses, instance post-processing and trainer module from
    the mirror (once per process)."""
    reason = missing_mirrors()
    if reason:
        raise RuntimeError(reason)
    tree = GitTree(mirrors_root() / POWERBEV / "repo")
    sys.meta_path.insert(0, PowerBEVImporter(tree, _stubs()))
    from efficientnet_pytorch import EfficientNet

    EfficientNet.from_pretrained = classmethod(lambda cls, name, **kwargs: cls.from_name(name))
    import powerbev.config
    import powerbev.losses
    import powerbev.models.powerbev
    import powerbev.trainer
    import powerbev.utils.instance

    return types.SimpleNamespace(
        get_cfg=powerbev.config.get_cfg, PowerBEV=powerbev.models.powerbev.PowerBEV,
        SegmentationLoss=powerbev.losses.SegmentationLoss, SpatialRegressionLoss=powerbev.losses.SpatialRegressionLoss,
        calculate_loss=powerbev.trainer.TrainingModule.calculate_loss,
        predict_instance_segmentation=powerbev.utils.instance.predict_instance_segmentation, commit=tree.commit)


@contextlib.contextmanager
def float64_cell_sums():
    """Within it, PowerBEV's BEV projection sums its cells in float64 (its ``VoxelsSumming``: a
    cumulative sum over all points of a sample, then differences, in the features' float32: a
    cell's sum carries the rounding of the whole running sum, 6e-6 of the largest BEV feature at
    the tests' tiny size, which training-mode BatchNorm amplifies to 6e-5 of the logits). Its
    algorithm and output dtype are unchanged."""
    module = sys.modules["powerbev.models.powerbev"]
    summing = module.VoxelsSumming

    class Float64Summing:
        @staticmethod
        def apply(x, geometry, ranks):
            sums, cells = summing.apply(x.double(), geometry, ranks)
            return sums.to(x.dtype), cells

    module.VoxelsSumming = Float64Summing
    try:
        yield
    finally:
        module.VoxelsSumming = summing


def powerbev_config(overrides: dict) -> AttributeConfig:
    """PowerBEV's config (its ``get_cfg``: config.py's defaults) merged with ``overrides`` (nested
    dict in its own key names, e.g. ``{"LIFT": {"X_BOUND": [-50, 50, 2.0]}}``)."""
    return load_powerbev().get_cfg(cfg_dict=overrides)


def build_powerbev(cfg: AttributeConfig) -> nn.Module:
    """PowerBEV's model with its uncertainty weights (set on the model by its training module)."""
    model = load_powerbev().PowerBEV(cfg)
    model.segmentation_weight = nn.Parameter(torch.tensor(0.0))
    model.flow_weight = nn.Parameter(torch.tensor(0.0))
    return model


def powerbev_losses(model: nn.Module, cfg: AttributeConfig, output: dict, labels: dict) -> dict:
    """PowerBEV's ``TrainingModule.calculate_loss`` (its loss functions and uncertainty weighting)."""
    ns = load_powerbev()
    losses = {"segmentation": ns.SegmentationLoss(
        class_weights=torch.Tensor(cfg.SEMANTIC_SEG.WEIGHTS), use_top_k=cfg.SEMANTIC_SEG.USE_TOP_K,
        top_k_ratio=cfg.SEMANTIC_SEG.TOP_K_RATIO, future_discount=cfg.FUTURE_DISCOUNT),
        "instance_flow": ns.SpatialRegressionLoss(norm=1.5, future_discount=cfg.FUTURE_DISCOUNT,
                                                  ignore_index=cfg.DATASET.IGNORE_INDEX)}
    trainer = types.SimpleNamespace(model=model, cfg=cfg, losses_fn=losses)
    return ns.calculate_loss(trainer, output, labels)


def save_lightning_checkpoint(model: nn.Module, path, cfg: AttributeConfig) -> None:
    """A checkpoint as PowerBEV's Lightning (1.2.5) training writes one: its module's ``state_dict``
    (the model under ``model.``) beside the epoch, step, hyper-parameters (``convert_to_dict``: plain
    dicts, as its train.py passes them) and the callbacks' states keyed by the callback's class."""
    state = {f"model.{key}": value for key, value in model.state_dict().items()}
    # Lightning 1.2 keys each callback's state by the callback's class: pickled by its name
    module_name, class_name = "pytorch_lightning.callbacks.model_checkpoint", "ModelCheckpoint"
    module = types.ModuleType(module_name)
    callback = type(class_name, (), {"__module__": module_name, "__qualname__": class_name})
    setattr(module, class_name, callback)
    callbacks = {callback: {"monitor": "vpq", "best_model_score": torch.tensor(0.338), "best_model_path": "x.ckpt"}}
    sys.modules[module_name] = module
    try:
        torch.save({"epoch": 19, "global_step": 1000, "pytorch-lightning_version": "1.2.5", "state_dict": state,
                    "callbacks": callbacks, "hyper_parameters": cfg.convert_to_dict(), "optimizer_states": [],
                    "lr_schedulers": []}, path)
    finally:
        del sys.modules[module_name]


# --------------------------------------------------------------------------- the reference's lifting
@functools.lru_cache(maxsize=None)
def lifting_source() -> tuple[str, str]:
    """(setup, per-frame lifting) statements of the reference's eval_lifted_2d.py."""
    source = GitTree(mirrors_root() / REFERENCE / "repo").read(LIFTING_SCRIPT)
    lines = source.splitlines()
    setup = [line for line in lines if line.startswith(("voxel_size", "pc_range", "dimension", "hmin", "hmax"))]
    start = next(i for i, line in enumerate(lines) if "instance_ = instance_seq[0,(t-1)]" in line)
    end = next(i for i, line in enumerate(lines) if "gt_segmentation = np.zeros" in line)
    body = [line[8:] for line in lines[start:end] if "nusc.get" not in line and "lidar_sample_calib[" not in line]
    return "\n".join(setup), "\n".join(body)


def reference_lifting(instance_seq: torch.Tensor, t: int, lidar_rotation, lidar_translation):
    """The reference's lifting of frame ``t`` (3..6) of PowerBEV's instance output
    ``instance_seq`` ``1 x T x 200 x 200`` with the LiDAR calibration (a pyquaternion Quaternion
    and a 3-vector: LIDAR_TOP in the ego frame) -> its ``pred_segmentation`` 512 x 512 x 40."""
    import numpy as np
    import torch.nn.functional as F

    setup, body = lifting_source()
    namespace = {"np": np, "torch": torch, "F": F, "instance_seq": instance_seq, "t": t,
                 "lidar_sensor_rotation": lidar_rotation,
                 "lidar_sensor_translation": np.asarray(lidar_translation, dtype=np.float64)[:, None]}
    exec(compile(setup, f"mirror:{LIFTING_SCRIPT}", "exec"), namespace)
    exec(compile(body, f"mirror:{LIFTING_SCRIPT}", "exec"), namespace)
    return namespace["pred_segmentation"]
