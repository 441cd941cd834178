"""factorgraph-cal: calibration of cable-driven parallel robots as a GTSAM factor graph.

The names below are what a calibration script needs; everything else is imported from its module
(docs/python.md). They are imported on first use (PEP 562 module ``__getattr__``): ``import
factorgraph_cal`` costs nothing, so that the command line starts fast; ``fc.calibrate`` loads the
solver when it is first touched.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "files.io": (
        "InputError",
        "load_measurements",
        "load_references",
        "load_robot",
        "save_measurements",
        "save_robot",
    ),
    "files.simulate": ("Dataset", "simulate"),
    "model.robot": ("Robot",),
    "model.measurements": ("Measurements",),
    "model.kinematics": ("FKResult", "forward_kinematics"),
    "calibration.solve": ("ProblemError", "Result", "calibrate"),
    "calibration.results": ("ResultsFile", "load_results"),
    "uncertainty.identifiability": ("NotIdentifiable",),
    "session.incremental": ("IncrementalCalibration",),
    "design.plan": ("make_plan", "next_best"),
    "report.cables": ("check_cables",),
    "report.certify": ("Certificate", "certify"),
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


def __dir__():
    return sorted(set(globals()) | set(__all__))


def package_version() -> str:
    """The installed package's version: the service's OpenAPI version and `factorgraph-cal --version`."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("factorgraph-cal")
    except PackageNotFoundError:  # a source tree that was never installed
        return "0+unknown"
