"""Frames in (loading, normalising, splitting) and procedural characters with ground truth."""
