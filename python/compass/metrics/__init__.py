"""Trajectory metrics: the KITTI odometry metric (two protocols), ATE, RPE, readers."""

from compass.metrics.kitti import evaluate, kitti_errors
from compass.metrics.trajectory import read_trajectory

__all__ = ["evaluate", "kitti_errors", "read_trajectory"]
