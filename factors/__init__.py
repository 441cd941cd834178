"""GTSAM factors for cable robot calibration: eq 1 in three forms,
eq 1 over swivelling pulleys, and the priors."""

import importlib

_EXPORTS = {
    "cable": (
        "attachment_transform",
        "cable_length_attachment_factor",
        "cable_length_factor",
        "cable_length_factor_stream",
        "cable_length_factors",
        "cable_length_factors_of",
        "fixed_pose_configuration_factor",
        "offset_from_value",
        "offset_value",
    ),
    "priors": ("gauge_factor", "offset_prior", "point_prior", "tracker_pose_prior", "tracker_pose_priors"),
    "pulley": (
        "PulleyBatch",
        "cable_model_factor",
        "cable_model_lengths",
        "cable_paths",
        "pulley_configuration_factor",
        "stretch",
    ),
}
"""Module (in this package) → the names it provides, imported on first use: the measurement models beside
them (numpy only) are imported by factorgraph_cal's model without GTSAM."""

_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = [
    "PulleyBatch",
    "attachment_transform",
    "cable_model_factor",
    "cable_model_lengths",
    "cable_paths",
    "cable_length_attachment_factor",
    "cable_length_factor",
    "cable_length_factor_stream",
    "cable_length_factors",
    "cable_length_factors_of",
    "fixed_pose_configuration_factor",
    "gauge_factor",
    "offset_from_value",
    "offset_prior",
    "offset_value",
    "point_prior",
    "pulley_configuration_factor",
    "stretch",
    "tracker_pose_prior",
    "tracker_pose_priors",
]


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # later look-ups skip this function
    return value
