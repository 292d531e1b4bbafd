"""Pictures of labels and forecasts: BEV and 3D views over t = 1..Nf (dark to light), motion
arrows, the six cameras, and GIF animations (``render_sequence``); the interactive 4D viewer, one
offline HTML page (``html.write_html``); Rerun recordings (``rrd.write_rrd``). docs/viz.md."""

from cam4docc.viz.figure import VizConfig
from cam4docc.viz.render import render_sequence
from cam4docc.viz.scene import OccupancyLayers, load_ground_truth, load_prediction

__all__ = ["VizConfig", "render_sequence", "OccupancyLayers", "load_ground_truth", "load_prediction"]
