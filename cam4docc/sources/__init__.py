"""Dataset sources: read a dataset through its own devkit into ``cam4docc.sources.records``."""
