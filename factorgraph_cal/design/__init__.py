"""Experiment design: the information each candidate pose adds, and the plan of poses to measure."""
