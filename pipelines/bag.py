"""Former home of the bag reader, which now lives in :mod:`pipelines.io.bag` (ROS 1 bags and
ROS 2 bag folders through rosbags' AnyReader); kept so ``from pipelines.bag import ...`` works."""

from .io.bag import (IMAGE_TYPES, POSE_TYPES, ImageSequence, PoseExport, PoseSequence, StampedImage, TopicInfo,
                     bag_topics, decode_image_message, export_poses, iter_images, read_images, read_poses,
                     stamp_seconds, tool_name)

__all__ = ["IMAGE_TYPES", "POSE_TYPES", "ImageSequence", "PoseExport", "PoseSequence", "StampedImage", "TopicInfo",
           "bag_topics", "decode_image_message", "export_poses", "iter_images", "read_images", "read_poses",
           "stamp_seconds", "tool_name"]
