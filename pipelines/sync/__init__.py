"""Time synchronisation of the tracker and the video: the clock offset between a tracker pose
stream and a video-derived pose stream (:func:`estimate_time_offset`), and the tracker pose of
every frame (:func:`pair_frames`). A tracker stamp of 0 means "tool not visible" and is never
used as a pose. Offset sign, everywhere: pose_tracker(t + offset_s) matches the frame at t."""

from .align import OffsetEstimate, estimate_time_offset, sync_estimate
from .pair import PairedFrames, pair_frames, sync_pair, write_frame_index, write_paired_tum
from .streams import (HIDDEN_STAMP, STATUSES, FrameTimes, PoseStream, pose_stream, read_frame_times,
                      read_tracker_tum)

__all__ = ["OffsetEstimate", "estimate_time_offset", "sync_estimate", "PairedFrames", "pair_frames", "sync_pair",
           "write_frame_index", "write_paired_tum", "HIDDEN_STAMP", "STATUSES", "FrameTimes", "PoseStream",
           "pose_stream", "read_frame_times", "read_tracker_tum"]
