"""Independent reference models (numpy/scipy only, no bond-graph engine).

Used to cross-check the bond-graph stages: MDH kinematics (:mod:`.mdh`),
Lagrange dynamics of chains and trees (:mod:`.lagrange`), the differential-drive
platform (:mod:`.platform`) and the whole nonholonomic mobile manipulator
(:mod:`.mobile`).  The finger
parameters live in ``library/data/finger.json``; see
``docs/reference_model.md`` for the schema.
"""
from __future__ import annotations

from pathlib import Path

from ..resources import library_dir

from .lagrange import LagrangeModel, LagrangeSimulation, RigidBody, load_model_dict, random_chain
from .mdh import (
    Kinematics,
    MDHJoint,
    forward_kinematics,
    joint_frames,
    mdh_transform,
    mount_transform,
    point_jacobian,
    support_matrix,
    validate_joints,
)

from .mobile import MobileManipulator, MobileSimulation

__all__ = [
    "FINGER_JSON",
    "MobileManipulator",
    "MobileSimulation",
    "mount_transform",
    "Kinematics",
    "LagrangeModel",
    "LagrangeSimulation",
    "MDHJoint",
    "RigidBody",
    "finger_model",
    "forward_kinematics",
    "joint_frames",
    "load_model_dict",
    "mdh_transform",
    "point_jacobian",
    "random_chain",
    "support_matrix",
    "validate_joints",
]

#: The single parameter source of the dexterous-hand finger (thesis Tables 2.7, 3.2, 3.3).
FINGER_JSON = library_dir() / "data" / "finger.json"


def finger_model(path: str | Path | None = None) -> LagrangeModel:
    """The Lagrange reference model of one finger, from ``finger.json``.

    Parameters
    ----------
    path : str or Path, optional
        Defaults to :data:`FINGER_JSON` (``library/data/finger.json``, bundled with the package).
    """
    return LagrangeModel.from_json(FINGER_JSON if path is None else path)
