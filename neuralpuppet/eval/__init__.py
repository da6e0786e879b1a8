"""Evaluation of fits against ground truth and against the paper's baselines (section 4)."""
