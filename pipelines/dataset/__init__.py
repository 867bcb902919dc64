"""Training sets: HDF5 files of frames, masks, depth and 6-DoF pose labels.

Reading side (imports only numpy and h5py): :class:`FrameDataset`, :class:`StereoPairDataset`,
:func:`collate`, :func:`open_training_set`.
Writing side and tools (need the full stack, imported on first use):
:func:`package_session`, :func:`package_part` (:mod:`.writer`), :func:`package_sessions` (many
sessions on Dask, :mod:`.distributed`), :func:`dataset_info`, :func:`verify_dataset`,
:func:`export_bop` (:mod:`.tools`). The file layout is documented in :mod:`.layout`;
:mod:`pipelines.samples.synthetic_dataset` (outside the library core) makes sessions and labels
for tests and benchmarks without a renderer.
"""

from .loader import FRAME_FIELDS, OBJECT_FIELDS, FrameDataset, StereoPairDataset, collate, open_training_set

__all__ = ["FRAME_FIELDS", "OBJECT_FIELDS", "FrameDataset", "StereoPairDataset", "collate", "open_training_set",
           "package_session", "package_part", "PackageResult", "package_sessions", "SessionsResult",
           "dataset_info", "verify_dataset", "VerifyReport", "export_bop", "BopExport"]

_LAZY = {"package_session": "writer", "package_part": "writer", "PackageResult": "writer",
         "package_sessions": "distributed", "SessionsResult": "distributed", "dataset_info": "tools",
         "verify_dataset": "tools", "VerifyReport": "tools", "export_bop": "tools", "BopExport": "tools"}


def __getattr__(name):
    if name in _LAZY:
        import importlib
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
