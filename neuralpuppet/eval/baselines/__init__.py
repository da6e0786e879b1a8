"""Baselines of the paper's Tables 1 and 2: dense optical flow and deforming autoencoders."""
