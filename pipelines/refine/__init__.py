"""Per-frame pose refinement of tracked objects by aligning their rendered silhouettes to the real
frames (region-based, SRT3D-style), with the tracker chain's pose as a Gaussian prior and both
stereo views at once: :mod:`.region` (the algorithm, arrays in and out) and
:mod:`.refine_files` (``ambfpp refine``: a session in, a refined session and a report out)."""

from .region import RefineError, RefineOutcome, RegionParams, View, decide, refine_pose

__all__ = ["RefineError", "RefineOutcome", "RegionParams", "View", "decide", "refine_pose"]
