"""Training sets: HDF5 files of frames, masks, depth and 6-DoF pose labels.

Reading side (imports only numpy and h5py): :class:`FrameDataset`, :func:`open_training_set`.
Writing side and tools (need the full stack, imported on first use):
:func:`package_session` (:mod:`.writer`), :func:`dataset_info`, :func:`verify_dataset`,
:func:`export_bop` (:mod:`.tools`). The file layout is documented in :mod:`.layout`;
:mod:`pipelines.samples.synthetic_dataset` (outside the library core) makes sessions and labels
for tests and benchmarks without a renderer.
"""

from .loader import FRAME_FIELDS, OBJECT_FIELDS, FrameDataset, open_training_set

__all__ = ["FRAME_FIELDS", "OBJECT_FIELDS", "FrameDataset", "open_training_set", "package_session", "PackageResult",
           "dataset_info", "verify_dataset", "VerifyReport", "export_bop", "BopExport"]

_LAZY = {"package_session": "writer", "PackageResult": "writer", "dataset_info": "tools",
         "verify_dataset": "tools", "VerifyReport": "tools", "export_bop": "tools", "BopExport": "tools"}


def __getattr__(name):
    if name in _LAZY:
        import importlib
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
