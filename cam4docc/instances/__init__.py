"""3D instance prediction: centres by 3D NMS at t = 0, association over t = 1..Nf by the
predicted 3D backward centripetal flow (see ``tracking`` for the pipeline).

Where the paper differs: it takes the instance centres as the local maxima of the t = 0 GMO
occupancy probability (``InstanceConfig(heatmap="probability")``). By default the centres here
come from flow votes (``heatmap="flow"``): each GMO voxel's probability is moved along its
predicted flow to the centre it points at, so one instance's votes pile up in one peak; the
probability of a solid object is a plateau with many equal local maxima (``centres``)."""

from cam4docc.instances.centres import InstanceConfig, assign_nearest, find_centres
from cam4docc.instances.tracking import instances_from_forecast, predict_instances, track_flat, track_instances

__all__ = [
    "InstanceConfig", "assign_nearest", "find_centres", "instances_from_forecast",
    "predict_instances", "track_flat", "track_instances",
]
