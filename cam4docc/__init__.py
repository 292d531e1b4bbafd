"""cam4docc: the Cam4DOcc benchmark for camera-only 4D occupancy forecasting.

Layers (data flows one way, a lower layer never imports a higher one)::

    errors, tasks, versions, arguments, geometry, config, io  ->  sources, synthetic  ->  builder
        ->  data  ->  models  ->  instances  ->  metrics  ->  engine  ->  viz  ->  zoo, demo, cli

Importing it checks that the installed torch and torchvision are a pair (``versions``).
"""

from cam4docc.versions import check_torch_pair

__version__ = "0.1.0"

check_torch_pair()
