"""GTSAM factors for cable robot calibration: eq 1 in three forms, eq 1 over swivelling pulleys, and the priors."""
from .cable import (
    attachment_transform, cable_length_attachment_factor, cable_length_factor, cable_length_factor_stream, cable_length_factors,
    cable_length_factors_of, fixed_pose_configuration_factor, offset_from_value, offset_value,
)
from .priors import gauge_factor, offset_prior, point_prior, tracker_pose_prior, tracker_pose_priors
from .pulley import PulleyBatch, cable_model_factor, cable_model_lengths, cable_paths, pulley_configuration_factor, stretch

__all__ = [
    "PulleyBatch", "attachment_transform", "cable_model_factor", "cable_model_lengths", "cable_paths", "cable_length_attachment_factor", "cable_length_factor",
    "cable_length_factor_stream", "cable_length_factors", "cable_length_factors_of", "fixed_pose_configuration_factor", "gauge_factor",
    "offset_from_value", "offset_prior", "offset_value", "point_prior", "pulley_configuration_factor", "stretch", "tracker_pose_prior", "tracker_pose_priors",
]
