"""Evaluation: segmentation metrics and the linear probe."""
