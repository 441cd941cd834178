"""factorgraph-cal: calibration of cable-driven parallel robots as a GTSAM factor graph."""
from .io import InputError, load_measurements, load_robot, save_measurements, save_robot
from .kinematics import FKResult, forward_kinematics, forward_kinematics_nr
from .measurements import Measurements
from .robot import (
    NotWrenchFeasible, Robot, Tensions, Uncertainty, Workspace, cable_lengths, jacobian_classical, jacobian_pose3,
    jacobian_rotation_vector, tension_distribution, wrench_matrix,
)
from .cables import CableProperties, check_cables, elastic_catenary
from .certify import Certificate, certify
from .identifiability import Identifiability, NotIdentifiable
from .incremental import IncrementalCalibration
from .results import summary, to_json, write_results
from .simulate import Dataset, simulate
from .solve import ProblemError, Result, calibrate

__all__ = [
    "Dataset", "FKResult", "InputError", "Measurements", "NotWrenchFeasible", "Robot", "Tensions", "Uncertainty", "Workspace",
    "cable_lengths", "forward_kinematics", "forward_kinematics_nr", "jacobian_classical", "jacobian_pose3",
    "jacobian_rotation_vector", "load_measurements", "load_robot", "save_measurements", "save_robot",
    "simulate", "tension_distribution", "wrench_matrix",
    "Identifiability", "NotIdentifiable", "ProblemError", "Result", "calibrate", "summary", "to_json", "write_results",
    "CableProperties", "Certificate", "IncrementalCalibration", "certify", "check_cables", "elastic_catenary",
]
