"""Measurements of the rig's instruments from recordings (tracker accuracy on a micrometer stage)."""

from .report import plot_tracker_accuracy, tracker_accuracy_markdown, write_tracker_accuracy_report
from .tracker_accuracy import TrackerAccuracyResult, analyze_tracker_accuracy, tracker_accuracy

__all__ = ["TrackerAccuracyResult", "tracker_accuracy", "analyze_tracker_accuracy", "write_tracker_accuracy_report",
           "plot_tracker_accuracy", "tracker_accuracy_markdown"]
