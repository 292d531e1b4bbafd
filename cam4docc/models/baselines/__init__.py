"""The baselines of the benchmark, registered by model name (``model.name``) with their losses
(``cam4docc.models.registry.MODELS`` / ``LOSSES``), so the engine trains and predicts them like
OCFNet: ``static_world`` (OpenOccupancy-C, present copied to the future), ``powerbev``
(PowerBEV's own network, ``powerbev_net``; PowerBEV-3D is its forecast lifted the reference's
way), ``spc`` and ``bev_ocfnet`` (OCFNet's parts forecasting in BEV, lifted along z: the former
PowerBEV-3D stand-in). Presets: ``cam4docc/configs/baselines/*.yaml``."""

# importing the modules registers their models (SPC: depth -> pseudo points -> forecast -> segment)
from cam4docc.models.baselines import bev_ocfnet, powerbev_net, spc, static_world
from cam4docc.models.baselines.bev_ocfnet import BEVOCFNet, BEVOCFNetLoss, bev_targets, lift_bev
from cam4docc.models.baselines.static_world import StaticWorldLoss, StaticWorldModel

__all__ = ["BEVOCFNet", "BEVOCFNetLoss", "StaticWorldLoss", "StaticWorldModel", "bev_targets", "lift_bev"]
