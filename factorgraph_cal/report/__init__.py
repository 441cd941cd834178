"""Readers of a calibration: the report and its figures, the cable-model check, certification."""
