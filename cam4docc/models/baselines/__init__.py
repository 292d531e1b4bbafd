"""The baselines of the benchmark, registered by model name (``model.name``) with their losses
(``cam4docc.models.registry.MODELS`` / ``LOSSES``), so the engine trains and predicts them like
OCFNet: ``static_world`` (OpenOccupancy-C, present copied to the future) and ``powerbev3d``
(PowerBEV's BEV forecast lifted along z), ``powerbev`` (PowerBEV's own network,
``powerbev_net``). Presets: ``cam4docc/configs/baselines/*.yaml``."""

# importing the modules registers their models (SPC: depth -> pseudo points -> forecast -> segment)
from cam4docc.models.baselines import powerbev, powerbev_net, spc, static_world
from cam4docc.models.baselines.powerbev import PowerBEV3D, PowerBEVLoss, bev_targets, lift_bev
from cam4docc.models.baselines.static_world import StaticWorldLoss, StaticWorldModel

__all__ = ["PowerBEV3D", "PowerBEVLoss", "StaticWorldLoss", "StaticWorldModel", "bev_targets", "lift_bev"]
