"""Modified Denavit–Hartenberg (MDH) kinematics for serial chains and trees.

This module is part of the *independent* reference model: it uses numpy only
and nothing from the bond-graph engine.

In
    A sequence of :class:`MDHJoint` (one revolute joint per body, each with a
    parent index, ``-1`` meaning the base), joint angles ``q`` and an optional
    constant ``base_transform`` (pose of frame 0 in the world frame).
Out
    :class:`Kinematics`: the world pose of every joint frame, the world
    position of every centre of mass, an optional tip pose, and geometric
    Jacobians of points attached to any body.

Convention (thesis eq. (3.4), Craig's modified DH)::

    g_{p(i) i} = Rot(x, alpha_{i-1}) Trans(x, a_{i-1}) Rot(z, theta_i) Trans(z, d_i),
    theta_i    = q_i + theta_offset_i,

where ``p(i)`` is the parent of joint ``i`` (``i - 1`` in a serial chain).  The
parameters ``alpha``, ``a`` of :class:`MDHJoint` ``i`` are the thesis'
``alpha_{i-1}``, ``a_{i-1}``, i.e. they are measured in the *parent* frame.

A joint may carry a constant *mount* ``pre = [R p; 0 1]`` (:func:`mount_transform`),
applied before its MDH transform: ``g_{p(i) i} = pre_i Rx Tx Rz Tz``.  This places
a sub-tree (a hand on a wrist, a head on a torso, a finger on a palm) whose own
frame 0 is not an MDH frame of the parent body.
All functions accept complex joint angles so that callers can differentiate
by the complex-step method (transposes are plain transposes, never conjugate).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bondgraph.errors import Diagnostic, ElaborationError

__all__ = [
    "MDHJoint",
    "Kinematics",
    "mdh_transform",
    "mount_transform",
    "validate_joints",
    "support_matrix",
    "joint_frames",
    "forward_kinematics",
    "point_jacobian",
]


@dataclass(frozen=True)
class MDHJoint:
    """One revolute joint in modified DH form.

    Parameters
    ----------
    alpha : float
        Twist ``alpha_{i-1}`` [rad]: angle from ``z_{p}`` to ``z_i`` about ``x_{p}``.
    a : float
        Length ``a_{i-1}`` [m]: distance from ``z_{p}`` to ``z_i`` along ``x_{p}``.
    d : float
        Offset ``d_i`` [m]: distance from ``x_{p}`` to ``x_i`` along ``z_i``.
    theta_offset : float
        Constant added to the joint variable: ``theta_i = q_i + theta_offset`` [rad].
    parent : int
        Index of the parent joint, ``-1`` for the base frame 0.  Parents must
        come before their children.
    name : str
        Optional label, e.g. ``"q1"``.
    pre : 4x4 array_like, optional
        Constant transform applied before the MDH transform (a mount):
        ``g_{p(i) i} = pre Rx(alpha) Tx(a) Rz(theta) Tz(d)``.  ``None`` is the
        identity.  Stored as a tuple of tuples, so joints stay comparable.
    """

    alpha: float
    a: float
    d: float
    theta_offset: float = 0.0
    parent: int = -1
    name: str = ""
    pre: tuple[tuple[float, ...], ...] | None = None

    def __post_init__(self) -> None:
        if self.pre is not None:
            try:
                rows = np.asarray(self.pre, dtype=float)
            except (TypeError, ValueError):
                return  # validate_joints reports it
            if rows.ndim == 2:
                object.__setattr__(self, "pre", tuple(tuple(r) for r in rows.tolist()))

    def pre_matrix(self) -> NDArray | None:
        """The mount ``pre`` as a (4, 4) array, or ``None``."""
        return None if self.pre is None else np.array(self.pre, dtype=float)


def mount_transform(R: ArrayLike, p: ArrayLike) -> NDArray:
    """The constant homogeneous transform ``[R p; 0 1]`` of a mount.

    Parameters
    ----------
    R : array_like, shape (3, 3)
        Child frame axes as the columns, in the parent body frame.
    p : array_like, shape (3,)
        Child frame origin in the parent body frame [m].
    """
    g = np.eye(4)
    g[:3, :3] = np.asarray(R, dtype=float).reshape(3, 3)
    g[:3, 3] = np.asarray(p, dtype=float).reshape(3)
    return g


def mdh_transform(alpha: complex | float, a: complex | float, theta: complex | float,
                  d: complex | float) -> NDArray:
    """Homogeneous transform of thesis eq. (3.4).

    Parameters
    ----------
    alpha, a, theta, d : float or complex
        ``alpha_{i-1}``, ``a_{i-1}``, ``theta_i``, ``d_i``.

    Returns
    -------
    numpy.ndarray, shape (4, 4)
        ``Rx(alpha) Tx(a) Rz(theta) Tz(d)``; complex if any input is complex.
    """
    ca, sa = np.cos(alpha), np.sin(alpha)
    ct, st = np.cos(theta), np.sin(theta)
    dtype = np.result_type(ca, ct, a, d, float)
    g = np.zeros((4, 4), dtype=dtype)
    g[0, :] = (ct, -st, 0.0, a)
    g[1, :] = (st * ca, ct * ca, -sa, -d * sa)
    g[2, :] = (st * sa, ct * sa, ca, d * ca)
    g[3, 3] = 1.0
    return g


def validate_joints(joints: Sequence[MDHJoint]) -> None:
    """Check the tree structure; raise one error listing every problem.

    Raises
    ------
    bondgraph.errors.ElaborationError
        If a parent index is not ``-1`` or an earlier joint, or a parameter is
        not finite.
    """
    diags: list[Diagnostic] = []
    for i, j in enumerate(joints):
        label = j.name or f"joint {i}"
        if not (-1 <= j.parent < i):
            diags.append(Diagnostic(
                f"{label}: parent {j.parent} must be -1 (base) or an earlier joint index < {i}",
                path=label))
        for field in ("alpha", "a", "d", "theta_offset"):
            if not np.isfinite(getattr(j, field)):
                diags.append(Diagnostic(f"{label}: {field} is not finite", path=label))
        if j.pre is not None:
            try:
                g = np.asarray(j.pre, dtype=float)
            except (TypeError, ValueError):
                g = np.full((1, 1), np.nan)
            if g.shape != (4, 4) or not np.all(np.isfinite(g)):
                diags.append(Diagnostic(f"{label}: pre must be a finite 4x4 transform", path=label))
            else:
                r = g[:3, :3]
                if (np.abs(r.T @ r - np.eye(3)).max() > 1e-9 or np.linalg.det(r) < 0
                        or np.abs(g[3] - (0.0, 0.0, 0.0, 1.0)).max() > 0):
                    diags.append(Diagnostic(
                        f"{label}: pre is not a rigid transform [R p; 0 1] with R a proper rotation",
                        path=label))
    if diags:
        raise ElaborationError(diagnostics=diags)


def support_matrix(joints: Sequence[MDHJoint]) -> NDArray[np.bool_]:
    """Which joints move which body.

    Returns
    -------
    numpy.ndarray of bool, shape (n, n)
        ``S[i, j]`` is True when joint ``j`` is joint ``i`` or one of its
        ancestors, i.e. when ``q_j`` moves body ``i``.
    """
    n = len(joints)
    support = np.zeros((n, n), dtype=bool)
    for i, j in enumerate(joints):
        if j.parent >= 0:
            support[i] = support[j.parent]
        support[i, i] = True
    return support


def joint_frames(joints: Sequence[MDHJoint], q: ArrayLike,
                 base_transform: ArrayLike | None = None) -> NDArray:
    """World poses of all joint frames.

    Parameters
    ----------
    joints : sequence of MDHJoint
        The tree, parents first.
    q : array_like, shape (n,)
        Joint angles [rad]; may be complex.
    base_transform : array_like, shape (4, 4), optional
        Pose of frame 0 in the world frame; identity when omitted.  May be
        complex (complex-step differentiation through a moving base).

    Returns
    -------
    numpy.ndarray, shape (n, 4, 4)
        ``frames[i]`` is the pose of frame ``i + 1`` (the frame of joint
        ``i``, 0-based) in the world frame; a joint's mount ``pre`` is applied
        before its MDH transform.
    """
    q = np.asarray(q)
    base = np.eye(4) if base_transform is None else np.asarray(base_transform)
    dtype = np.result_type(q, base, float)
    frames = np.zeros((len(joints), 4, 4), dtype=dtype)
    for i, j in enumerate(joints):
        parent = base if j.parent < 0 else frames[j.parent]
        if j.pre is not None:
            parent = parent @ np.asarray(j.pre, dtype=float)
        frames[i] = parent @ mdh_transform(j.alpha, j.a, q[i] + j.theta_offset, j.d)
    return frames


def point_jacobian(frames: NDArray, support_row: NDArray[np.bool_],
                   point: NDArray) -> tuple[NDArray, NDArray]:
    """Geometric Jacobian of a point fixed to one body.

    Parameters
    ----------
    frames : numpy.ndarray, shape (n, 4, 4)
        World poses from :func:`joint_frames`.
    support_row : numpy.ndarray of bool, shape (n,)
        Row of :func:`support_matrix` for the body carrying the point.
    point : numpy.ndarray, shape (3,)
        World position of the point.

    Returns
    -------
    (J_v, J_w) : tuple of numpy.ndarray, each shape (3, n)
        Linear velocity ``v = J_v qd`` of the point and angular velocity
        ``w = J_w qd`` of its body, both in world coordinates.  Column ``j`` is
        ``z_j x (p - o_j)`` and ``z_j`` for supporting joints, zero otherwise.
    """
    n = frames.shape[0]
    dtype = np.result_type(frames, point)
    jv = np.zeros((3, n), dtype=dtype)
    jw = np.zeros((3, n), dtype=dtype)
    for j in np.flatnonzero(support_row):
        z = frames[j, :3, 2]
        jw[:, j] = z
        jv[:, j] = np.cross(z, point - frames[j, :3, 3])
    return jv, jw


@dataclass(frozen=True)
class Kinematics:
    """Result of :func:`forward_kinematics`.

    Attributes
    ----------
    frames : numpy.ndarray, shape (n, 4, 4)
        World pose of each joint frame.
    coms : numpy.ndarray, shape (n, 3) or None
        World position of each body's centre of mass.
    tip : numpy.ndarray, shape (4, 4) or None
        World pose of the tip frame.
    support : numpy.ndarray of bool, shape (n, n)
        See :func:`support_matrix`.
    """

    frames: NDArray
    coms: NDArray | None
    tip: NDArray | None
    support: NDArray[np.bool_]

    def jacobian(self, body: int, point: NDArray) -> tuple[NDArray, NDArray]:
        """Geometric Jacobian ``(J_v, J_w)`` of a world ``point`` fixed to ``body``."""
        return point_jacobian(self.frames, self.support[body], point)

    def tip_jacobian(self, tip_parent: int) -> tuple[NDArray, NDArray]:
        """Geometric Jacobian of the tip frame origin (tip fixed to ``tip_parent``)."""
        if self.tip is None:
            raise ElaborationError("this kinematic model has no tip frame")
        return point_jacobian(self.frames, self.support[tip_parent], self.tip[:3, 3])


def forward_kinematics(joints: Sequence[MDHJoint], q: ArrayLike, *,
                       base_transform: ArrayLike | None = None,
                       coms: ArrayLike | None = None,
                       tip: MDHJoint | None = None) -> Kinematics:
    """Frames, centres of mass and tip pose for one configuration.

    Parameters
    ----------
    joints : sequence of MDHJoint
        The tree, parents first.
    q : array_like, shape (n,)
        Joint angles [rad]; may be complex.
    base_transform : array_like, shape (4, 4), optional
        Pose of frame 0 in the world frame.
    coms : array_like, shape (n, 3), optional
        Centre of mass of body ``i`` expressed in frame ``i``.
    tip : MDHJoint, optional
        A fixed frame attached to joint ``tip.parent`` (``-1`` = base) by
        ``Rx(alpha) Tx(a) Rz(theta_offset) Tz(d)``.

    Returns
    -------
    Kinematics
    """
    validate_joints(joints)
    frames = joint_frames(joints, q, base_transform)
    com_world = None
    if coms is not None:
        c = np.asarray(coms, dtype=float)
        com_world = np.einsum("nij,nj->ni", frames[:, :3, :3], c) + frames[:, :3, 3]
    tip_pose = None
    if tip is not None:
        if tip.parent < 0:
            parent = np.eye(4) if base_transform is None else np.asarray(base_transform, float)
        else:
            parent = frames[tip.parent]
        tip_pose = parent @ mdh_transform(tip.alpha, tip.a, tip.theta_offset, tip.d)
    return Kinematics(frames, com_world, tip_pose, support_matrix(joints))
