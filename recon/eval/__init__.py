"""Evaluation: camera poses against ground truth (more metrics to come: clouds, stereo)."""
