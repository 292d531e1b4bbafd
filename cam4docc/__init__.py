"""cam4docc: the Cam4DOcc benchmark for camera-only 4D occupancy forecasting.

Layers (data flows one way, a lower layer never imports a higher one)::

    errors, geometry, config, io  ->  sources, synthetic  ->  builder  ->  data  ->  models
        ->  instances  ->  metrics  ->  engine  ->  viz  ->  cli
"""

__version__ = "0.1.0"
