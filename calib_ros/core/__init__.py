"""Shared geometry of both pipelines: cameras, rotations, targets, stereo, triangulation."""
