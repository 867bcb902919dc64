"""AMBF++ rospy side: the only package that imports rospy, genpy or ROS messages.

It depends on :mod:`pipelines` (never the other way round).
"""
