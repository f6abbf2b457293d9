"""The audit of a recording: reading it, its verdict and report, recompute, plots."""
