"""The pure mathematics of the law: numpy, scipy and the standard library only (no I/O,
no threads, no clock), so one robot's agent and the central loop compute with the same code."""
