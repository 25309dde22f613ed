"""Evaluation: depth-map metrics against ground truth (depth) and point-cloud metrics (pointcloud)."""
