"""Public reading and writing API of the Cam4DOcc formats (see ``docs/format.md``).

Built labels (``cam4docc build``) are read with ``list_sequences``, ``read_labels``,
``read_instances`` and ``read_flow``; forecasts are written with ``write_prediction`` and
read back by ``cam4docc eval``.
"""

from cam4docc.io.labels import (
    CLASS_NAMES,
    FREE,
    GMO,
    GSO,
    IGNORE,
    CameraMeta,
    DatasetIndex,
    FrameMeta,
    InstanceMeta,
    LabelFormatError,
    SequenceLabels,
    SequenceMeta,
    list_sequences,
    read_flow,
    read_index,
    read_instances,
    read_labels,
    read_meta,
    sequence_exists,
    write_index,
    write_sequence,
)
from cam4docc.io.predictions import read_prediction, read_sparse_prediction, write_prediction, write_sparse_prediction
from cam4docc.io.sparse import SparseFrames

__all__ = [name for name in dir() if not name.startswith("_")]
