"""Incremental calibration: iSAM2 sessions fed configurations one at a time."""
