"""Demos, skill segmentation, progress labels and local-frame datasets."""
