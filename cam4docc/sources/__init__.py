"""Dataset sources: read a dataset through its own devkit into ``cam4docc.sources.records``.

Every source implements ``base.Source`` (nuScenes: ``nuscenes.NuScenesSource``, Lyft:
``lyft.LyftSource``); ``open_source(name, ...)`` opens one by name. A new dataset is one more
module with an opener, named in ``base.SOURCES``.
"""

from cam4docc.sources.base import (
    SOURCES,
    SceneInfo,
    Source,
    SourceError,
    UnknownSourceError,
    open_source,
    source_options,
)

__all__ = ["SOURCES", "SceneInfo", "Source", "SourceError", "UnknownSourceError", "open_source", "source_options"]
