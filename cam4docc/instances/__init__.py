"""3D instance prediction: centres by 3D NMS at t = 0, association over t = 1..Nf by the
predicted 3D backward centripetal flow (see ``tracking`` for the pipeline)."""

from cam4docc.instances.centres import InstanceConfig, assign_nearest, find_centres
from cam4docc.instances.tracking import instances_from_forecast, predict_instances, track_flat, track_instances

__all__ = [
    "InstanceConfig", "assign_nearest", "find_centres", "instances_from_forecast",
    "predict_instances", "track_flat", "track_instances",
]
