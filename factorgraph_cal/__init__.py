"""factorgraph-cal: calibration of cable-driven parallel robots as a GTSAM factor graph.

The public API below is imported on first use (PEP 562 module ``__getattr__``): ``import
factorgraph_cal`` costs nothing, so that the command line starts fast; ``fc.calibrate`` loads the
solver when it is first touched.
"""
from __future__ import annotations

import importlib
import sys
import types

_EXPORTS = {
    "files.io": ("InputError", "load_measurements", "load_references", "load_robot", "save_measurements", "save_robot"),
    "model.kinematics": ("FKResult", "forward_kinematics", "forward_kinematics_nr"),
    "model.measurements": ("Measurements",),
    "model.robot": ("NotWrenchFeasible", "Robot", "Tensions", "Uncertainty", "Workspace", "cable_lengths", "jacobian_classical",
              "jacobian_pose3", "jacobian_rotation_vector", "tension_distribution", "wrench_matrix"),
    "report.cables": ("CableProperties", "check_cables", "elastic_catenary"),
    "report.certify": ("Certificate", "certify"),
    "uncertainty.identifiability": ("Identifiability", "NotIdentifiable"),
    "session.incremental": ("IncrementalCalibration",),
    "uncertainty.covariance": ("Considered", "Covariance"),
    "uncertainty.consider": ("CableParameter", "consider_covariance", "register"),
    "calibration.results": ("SCHEMA_VERSION", "ResultsFile", "load_results", "summary", "to_json", "write_results"),
    "files.simulate": ("Dataset", "simulate"),
    "calibration.solve": ("Diagnostics", "Estimate", "Poses", "ProblemError", "Result", "Validation", "calibrate"),
    "calibration.tracker_frame": ("TrackerFrame",),
}
"""Module (in this package) → the public names it provides."""

_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = sorted(_MODULE_OF)


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def package_version() -> str:
    """The installed package's version: the service's OpenAPI version and `factorgraph-cal --version`."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("factorgraph-cal")
    except PackageNotFoundError:  # a source tree that was never installed
        return "0+unknown"


def __dir__():
    return sorted(set(globals()) | set(__all__))


class _Package(types.ModuleType):
    """This package, keeping the functions ``certify`` and ``simulate`` public under their names.

    Importing the submodule ``factorgraph_cal.report.certify`` makes the import system set the package
    attribute ``certify`` to that submodule, which would hide the function once the command line (or
    anyone) has imported the submodule. Eager imports used to overwrite it with the function; here
    the attribute takes the function of the same name whenever it is set to its submodule.
    ``from factorgraph_cal.report.certify import ...`` is unaffected (it reads sys.modules).
    """

    def __setattr__(self, name, value):
        if isinstance(value, types.ModuleType) and _MODULE_OF.get(name) == name:
            value = getattr(value, name)
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
