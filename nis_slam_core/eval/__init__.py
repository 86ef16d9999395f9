"""Evaluation metrics: trajectories, meshes, semantics, objects."""
