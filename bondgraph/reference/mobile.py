"""Lagrange reference of the nonholonomic mobile manipulator (thesis 3.1.3).

The independent reference for the bond-graph robots of ``robots/``: numpy and
scipy only, nothing from the bond-graph stages.  It reads the same tables as
the ``.bg`` robots: ``library/data/robot.json`` (``platform``, ``upper_body``,
``hand_mounts``, ``head``, ``neck_mount``), ``data/hand.json`` and
``data/finger.json``.

In
    A robot table (:meth:`MobileManipulator.from_robot` / :meth:`from_dict`), or
    the kinematic tree, bodies and :class:`~.platform.PlatformParams` directly.
Out
    The terms of the constrained dynamics (3.9)

        M(q) q'' + C(q, q') q' + F(q) + A(q)^T lambda = E tau,    A(q) q' = 0,

    their reduction (3.12)-(3.14)/(3.17) by ``q' = S(q) zeta``

        M_bar zeta' + C_bar zeta + F_bar = E_bar tau,
        M_bar = S^T M S,  C_bar = S^T C S + S^T M S',  F_bar = S^T F,  E_bar = S^T E,

    forward and inverse dynamics, the constraint force ``lambda``, energies, the
    computed-torque law (3.106) and :class:`MobileSimulation` results.

Coordinates (``platform=True``)::

    q    = [x_c, y_c, phi, theta_r, theta_l, q_w1, q_w2, q_r1..q_r7, q_l1..q_l7, (hands), (head)]
    zeta = [theta_r', theta_l', q_w1', ..., (hands), (head)]

``(x_c, y_c)`` is the origin of the platform frame B (the midpoint of the
driving-wheel axle, x_B forward, z_B up) and ``phi`` its heading, so the pose of
B is ``Trans(x_c, y_c, 0) Rz(phi)``.  The three constraint rows of ``A`` are the
no-slip condition (3.2) and the rolling of each wheel; ``S = blockdiag(S_v, I)``
with ``S_v`` of (3.28) extended by the identity on the wheel angles, so
``E = [0; I]`` (the torques act on the wheel angles and the joints) and
``E_bar = I`` (= ``S_v^T E_v`` with ``E_v`` of (3.27)).  With ``platform=False``
the base is fixed (frame 0 of the upper body is the world frame) and
``S = E = I``.

Method.  Every body (the chassis, the two wheels, the waist, arm, finger and
head links) is a node of one kinematic tree whose root is B.  A node is a
revolute MDH joint (eq. (3.4)) driven by one coordinate, optionally after a
constant mount ``[R p; 0 1]`` (:attr:`~.mdh.MDHJoint.pre`: the waist on B, a hand
on a wrist, a finger on the palm, the neck on the upper body); the chassis is a
node with no joint.  The ring and little fingers are coupled joint by joint
(thesis 2.2.2.1): a little-finger node is driven by the ring finger's
coordinate, so it adds inertia but no coordinate.  The Lagrangian of all the
bodies, with the base pose as coordinates, is

    L(q, q') = sum_b 1/2 m_b |v_b|^2 + 1/2 w_b^T R_b I_b R_b^T w_b  +  sum_b m_b g . c_b(q),

where ``w_b`` and ``v_b`` (of the COM ``c_b``) follow from the joint axes as
geometric Jacobians (``M = sum_b m_b J_v^T J_v + J_w^T R I R^T J_w``, as in
:mod:`.lagrange`).  The Euler-Lagrange equations give ``M q'' + b = E tau +
constraint forces`` with the bias

    b(q, q') = C(q, q') q' + F(q) = (dM/dt) q' - dL/dq,

both terms taken by complex-step differentiation (``h = 1e-30``, exact to
rounding): ``dM/dt q' = Im M(q + i h q') q' / h`` and ``dL/dq_k = Im L(q + i h
e_k, q') / h``, the latter for all ``k`` at once (the kinematics is vectorised
over a batch of configurations).  ``C`` itself (for Property 3.2) uses the
Christoffel symbols of ``dM/dq``.  Friction, motor inertias and disturbances of
(3.9) are not modelled; the wheels' inertia about a vertical axis is neglected
(robot.json), each wheel is a point mass m_w at ``+-b_v/2`` on the axle with
spin inertia I_w.
"""
from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.integrate import solve_ivp

from bondgraph.errors import Diagnostic, ElaborationError, SimulationError

from .lagrange import RigidBody, _gain
from .mdh import MDHJoint, mount_transform, validate_joints
from .platform import ROBOT_JSON, PlatformParams

__all__ = ["MobileManipulator", "MobileSimulation", "FINGER_LETTERS"]

_COMPLEX_STEP = 1e-12  # see the module docstring: 1e-30 would drive deep products into subnormals
#: Finger letters of the robot's names (rh_t1 ...): thumb, index, middle, ring, little (hand.json order).
FINGER_LETTERS = ("t", "i", "m", "r", "l")
_RX_MINUS_90 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # z -> +y

TorqueFunction = Callable[[float, NDArray, NDArray], ArrayLike]


@dataclass
class MobileSimulation:
    """Trajectory returned by :meth:`MobileManipulator.simulate`.

    Attributes
    ----------
    t : numpy.ndarray, shape (N,)
        Time [s].
    q : numpy.ndarray, shape (N, p)
        Generalised coordinates (:attr:`MobileManipulator.coordinate_names`).
    zeta : numpy.ndarray, shape (N, m)
        Reduced velocities (:attr:`MobileManipulator.velocity_names`).
    coordinate_names, velocity_names : list of str
    platform : PlatformParams or None
        Used for the derived signals ``v_c`` and ``omega_c``.
    solution : scipy OdeResult
        The raw ``solve_ivp`` result.
    """

    t: NDArray
    q: NDArray
    zeta: NDArray
    coordinate_names: list[str]
    velocity_names: list[str]
    platform: PlatformParams | None = None
    solution: Any = field(repr=False, default=None)

    def signals(self) -> dict[str, NDArray]:
        """Every signal under the robot's output names.

        ``time``, the coordinates (``x_c``, ``y_c``, ``phi``, ``theta_r``,
        ``theta_l``, ``q_<j>``), the velocities (``omega_r``, ``omega_l``,
        ``w_<j>``) and, with a platform, ``v_c`` and ``omega_c``.
        """
        out: dict[str, NDArray] = {"time": self.t}
        for k, name in enumerate(self.coordinate_names):
            out[name] = self.q[:, k]
        for k, name in enumerate(self.velocity_names):
            out[name] = self.zeta[:, k]
        if self.platform is not None:
            p = self.platform
            out["v_c"] = 0.5 * p.r_v * (self.zeta[:, 0] + self.zeta[:, 1])
            out["omega_c"] = p.r_v / p.b_v * (self.zeta[:, 0] - self.zeta[:, 1])
        return out


def _load(path: str | Path) -> dict[str, Any]:
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)


def _sibling(robot_path: Path, name: str) -> Path:
    here = robot_path.parent / name
    return here if here.is_file() else ROBOT_JSON.parent / name


class MobileManipulator:
    """The mobile manipulator (platform, waist, two arms, optional hands and head), by Lagrange.

    Parameters
    ----------
    joints : sequence of MDHJoint
        The body tree above the platform frame B (parents first; ``parent = -1``
        means B, or the world frame when ``platform`` is None).  A joint's
        ``pre`` is its mount.
    bodies : sequence of RigidBody
        One per joint; masses >= 0 (zero allowed, e.g. for limit checks).
    coordinates : sequence of int
        For each joint, the index of its coordinate among the body coordinates
        (several joints may share one: the coupled little finger).
    names : sequence of str
        Name ``<j>`` of each body coordinate (``w1``, ``r1``, ``rh_t1`` ...): the
        coordinate is ``q_<j>``, its rate ``w_<j>``, its torque ``tau_<j>``.
    platform : PlatformParams, optional
        The differential-drive platform; ``None`` fixes the base.
    gravity : array_like, shape (3,)
        World frame [m/s^2].
    name : str

    Raises
    ------
    bondgraph.errors.ElaborationError
        Listing every inconsistency at once.
    """

    def __init__(self, joints: Sequence[MDHJoint], bodies: Sequence[RigidBody],
                 coordinates: Sequence[int], names: Sequence[str], *,
                 platform: PlatformParams | None = None,
                 gravity: ArrayLike = (0.0, 0.0, -9.81), name: str = "") -> None:
        self.platform = platform
        self.name = name
        self.gravity_vector = np.asarray(gravity, dtype=float).reshape(3)
        self.body_joints = tuple(joints)
        self.body_names = [str(n) for n in names]
        self._check(joints, bodies, coordinates)
        nb = len(self.body_names)
        base = 5 if platform is not None else 0
        nodes: list[MDHJoint] = []
        coord: list[int] = []
        masses: list[float] = []
        coms: list[NDArray] = []
        inertias: list[NDArray] = []
        if platform is not None:
            p = platform
            nodes.append(MDHJoint(0.0, 0.0, 0.0, parent=-1, name="chassis"))
            coord.append(-1)
            masses.append(p.m_c)
            coms.append(np.array([p.d, 0.0, 0.0]))
            inertias.append(np.diag([0.0, 0.0, p.I_c]))
            for k, side in ((3, -1.0), (4, 1.0)):  # right wheel at y_B = -b_v/2; spin axis +y_B
                nodes.append(MDHJoint(0.0, 0.0, 0.0, parent=-1, name="wheel_" + "rl"[k - 3],
                                      pre=mount_transform(_RX_MINUS_90, (0.0, side * p.b_v / 2, 0.0))))
                coord.append(k)
                masses.append(p.m_w)
                coms.append(np.zeros(3))
                inertias.append(np.diag([0.0, 0.0, p.I_w]))
        shift = len(nodes)
        for j, b, c in zip(joints, bodies, coordinates):
            nodes.append(MDHJoint(j.alpha, j.a, j.d, j.theta_offset,
                                  parent=j.parent + shift if j.parent >= 0 else -1,
                                  name=j.name, pre=j.pre))
            coord.append(base + int(c))
            masses.append(float(b.mass))
            coms.append(np.asarray(b.com, dtype=float).reshape(3))
            inertias.append(np.asarray(b.inertia, dtype=float).reshape(3, 3))
        self.nodes = tuple(nodes)
        self.n_coordinates = base + nb
        self.n_velocities = self.n_coordinates - (3 if platform is not None else 0)
        self._coord = np.array(coord, dtype=int)
        self._mass = np.array(masses)
        self._com = np.array(coms).reshape(-1, 3)
        self._inertia = np.array(inertias).reshape(-1, 3, 3)
        nn = len(nodes)
        self._parent = np.array([j.parent for j in nodes], dtype=int)
        self._alpha = np.array([j.alpha for j in nodes])
        self._a = np.array([j.a for j in nodes])
        self._d = np.array([j.d for j in nodes])
        self._offset = np.array([j.theta_offset for j in nodes])
        self._pre = np.array([np.eye(4) if j.pre is None else np.asarray(j.pre) for j in nodes])
        self._mounted = np.array([i for i, j in enumerate(nodes) if j.pre is not None], dtype=int)
        support = np.zeros((nn, nn))
        depth = np.zeros(nn, dtype=int)
        for i, j in enumerate(nodes):
            if j.parent >= 0:
                support[i] = support[j.parent]
                depth[i] = depth[j.parent] + 1
            support[i, i] = 1.0
        moving = self._coord >= 0
        self._support = support * moving[None, :]   # fixed nodes (the chassis) move nothing
        self._levels = [np.flatnonzero(depth == k) for k in range(depth.max() + 1)] if nn else []
        self._P = np.zeros((nn, self.n_coordinates))  # joint rate = P @ q'
        self._P[np.flatnonzero(moving), self._coord[moving]] = 1.0
        # nodes grouped so that each group drives distinct coordinates (the Jacobian gathers)
        groups: list[tuple[list[int], list[int]]] = []
        for i in np.flatnonzero(moving):
            for nodes_, cols_ in groups:
                if self._coord[i] not in cols_:
                    nodes_.append(int(i))
                    cols_.append(int(self._coord[i]))
                    break
            else:
                groups.append(([int(i)], [int(self._coord[i])]))
        self._column_groups = [(np.array(a), np.array(b)) for a, b in groups]
        # names
        if platform is not None:
            self.coordinate_names = ["x_c", "y_c", "phi", "theta_r", "theta_l"]
            self.velocity_names = ["omega_r", "omega_l"]
            self.input_names = ["tau_wheel_r", "tau_wheel_l"]
        else:
            self.coordinate_names, self.velocity_names, self.input_names = [], [], []
        self.coordinate_names += [f"q_{n}" for n in self.body_names]
        self.velocity_names += [f"w_{n}" for n in self.body_names]
        self.input_names += [f"tau_{n}" for n in self.body_names]

    # ------------------------------------------------------------------ setup
    def _check(self, joints, bodies, coordinates) -> None:
        validate_joints(joints)
        diags: list[Diagnostic] = []
        nb = len(self.body_names)
        if not (len(joints) == len(bodies) == len(coordinates)):
            diags.append(Diagnostic(f"{len(joints)} joints, {len(bodies)} bodies and "
                                    f"{len(coordinates)} coordinate indices: they must match"))
        if len(set(self.body_names)) != nb:
            diags.append(Diagnostic("coordinate names are not unique"))
        used = set()
        for i, (j, c) in enumerate(zip(joints, coordinates)):
            if not (0 <= int(c) < nb):
                diags.append(Diagnostic(f"{j.name or i}: coordinate index {c} is not in 0..{nb - 1}",
                                        path=j.name))
            used.add(int(c))
        if used != set(range(nb)) and not diags:
            diags.append(Diagnostic(f"coordinates {sorted(set(range(nb)) - used)} drive no joint"))
        for i, b in enumerate(bodies):
            label = joints[i].name if i < len(joints) else f"body {i}"
            inertia = np.asarray(b.inertia, dtype=float)
            if not (np.isfinite(b.mass) and b.mass >= 0):
                diags.append(Diagnostic(f"{label}: mass must be >= 0, got {b.mass}", path=label))
            if np.asarray(b.com).shape != (3,):
                diags.append(Diagnostic(f"{label}: com must have 3 components", path=label))
            if inertia.shape != (3, 3):
                diags.append(Diagnostic(f"{label}: inertia must be 3x3", path=label))
                continue
            scale = max(np.abs(inertia).max(), 1e-300)
            if np.abs(inertia - inertia.T).max() > 1e-12 * scale:
                diags.append(Diagnostic(f"{label}: inertia is not symmetric", path=label))
            elif np.linalg.eigvalsh(inertia).min() < -1e-12 * scale:
                diags.append(Diagnostic(f"{label}: inertia is not positive semi-definite", path=label))
        if diags:
            raise ElaborationError(diagnostics=diags)

    @classmethod
    def from_robot(cls, path: str | Path | None = None, *, platform: bool = True,
                   hands: bool = False, head: bool = False,
                   hand_path: str | Path | None = None,
                   finger_path: str | Path | None = None) -> MobileManipulator:
        """The robot of a robot.json file (default: the bundled ``library/data/robot.json``).

        Parameters
        ----------
        path : str or Path, optional
            The robot table.
        platform : bool
            Mount the upper body on the differential-drive platform (18 DOF);
            False gives the fixed-base upper body (16 DOF).
        hands : bool
            Add a hand (``hand.json`` + ``finger.json``, 16 DOF) on each wrist (+32).
        head : bool
            Add the head (neck and eyes, 6 DOF) on the upper body.
        hand_path, finger_path : str or Path, optional
            Default: ``hand.json`` / ``finger.json`` beside ``path``, else the bundled ones.
        """
        path = ROBOT_JSON if path is None else Path(path)
        hand = finger = None
        if hands:
            hand = _load(hand_path or _sibling(path, "hand.json"))
            finger = _load(finger_path or _sibling(path, "finger.json"))
        return cls.from_dict(_load(path), platform=platform, hand=hand, finger=finger, head=head)

    @classmethod
    def from_dict(cls, robot: Mapping[str, Any], *, platform: bool = True,
                  hand: Mapping[str, Any] | None = None, finger: Mapping[str, Any] | None = None,
                  head: bool = False) -> MobileManipulator:
        """Build from the parsed tables (see :meth:`from_robot`); hands when ``hand`` and ``finger`` are given."""
        joints: list[MDHJoint] = []
        bodies: list[RigidBody] = []
        coords: list[int] = []
        names: list[str] = []
        diags: list[Diagnostic] = []

        def add_table(rows, prefix: str, *, root_parent: int, root_pre, coord_of=None,
                      name_of=None) -> list[int]:
            """Append rows; return their joint indices."""
            first = len(joints)
            out = []
            for i, row in enumerate(rows):
                try:
                    parent = int(row.get("parent", i - 1))
                    joints.append(MDHJoint(
                        float(row.get("alpha", 0.0)), float(row.get("a", 0.0)), float(row.get("d", 0.0)),
                        float(row.get("theta_offset", 0.0)),
                        parent=root_parent if parent < 0 else first + parent,
                        name=prefix + str(row.get("name", f"q{i + 1}")),
                        pre=root_pre if parent < 0 else None))
                    bodies.append(RigidBody(float(row["mass"]),
                                            np.asarray(row.get("com", (0.0, 0.0, 0.0)), dtype=float),
                                            np.asarray(row["inertia"], dtype=float)))
                except (KeyError, TypeError, ValueError) as exc:
                    diags.append(Diagnostic(f"{prefix}row {i}: bad or missing field ({exc})", path=prefix))
                    continue
                if coord_of is None:
                    coords.append(len(names))
                    nm = str(row.get("name", f"q{i + 1}"))
                    names.append(name_of(nm) if name_of else (nm[2:] if nm.startswith("q_") else nm))
                else:
                    coords.append(coord_of[i])
                out.append(len(joints) - 1)
            return out

        def mount(m) -> NDArray:
            return mount_transform(m["R"], m["p"])

        try:
            ub = robot["upper_body"]
            waist = mount(robot["platform"]["waist_mount"]) if platform else None
        except (KeyError, TypeError) as exc:
            raise ElaborationError(f"robot table needs 'upper_body' and 'platform.waist_mount' ({exc})") from exc
        add_table(ub["joints"], "", root_parent=-1, root_pre=waist)
        index = {j.name: k for k, j in enumerate(joints)}

        def add_hands_and_head() -> None:
            if hand is not None:
                if finger is None:
                    raise ElaborationError("hands need the finger table (finger.json)")
                for side, letter in (("right", "r"), ("left", "l")):
                    hm = robot["hand_mounts"][side]
                    palm = mount(hm)
                    ring_coords: list[int] = []
                    for k, fdef in enumerate(hand["fingers"]):
                        pre = palm @ mount(fdef)
                        fl = FINGER_LETTERS[k]
                        rows = finger["joints"]
                        if fl == "l":  # the little finger follows the ring finger (2.2.2.1)
                            add_table(rows, f"{letter}h_{fl}:", root_parent=index[hm["body"]], root_pre=pre,
                                      coord_of=ring_coords)
                            continue
                        before = len(names)
                        add_table(rows, f"{letter}h_{fl}:", root_parent=index[hm["body"]], root_pre=pre,
                                  name_of=lambda nm, h=f"{letter}h_{fl}": h + (nm[1:] if nm.startswith("q") else nm))
                        if fl == "r":
                            ring_coords = list(range(before, len(names)))
            if head:
                nm = robot["neck_mount"]
                add_table(robot["head"]["joints"], "", root_parent=index[nm["body"]], root_pre=mount(nm))

        try:
            add_hands_and_head()
        except (KeyError, TypeError, IndexError) as exc:
            raise ElaborationError(f"robot table: bad or missing hand/head entry ({exc!r})") from exc
        if diags:
            raise ElaborationError(diagnostics=diags)
        return cls(joints, bodies, coords, names,
                   platform=PlatformParams(**_planar_from(robot["platform"])) if platform else None,
                   gravity=robot.get("gravity", ub.get("gravity", (0.0, 0.0, -9.81))),
                   name=str(robot.get("name", "")))

    # ------------------------------------------------------------- kinematics
    def _vec(self, x: ArrayLike, n: int) -> NDArray:
        x = np.asarray(x)
        if x.shape != (n,):
            raise ValueError(f"expected a vector of length {n}, got shape {x.shape}")
        return x

    def _base(self, qb: NDArray) -> NDArray:
        """(B, 4, 4) pose of B (identity without a platform)."""
        nb = qb.shape[0]
        g = np.zeros((nb, 4, 4), dtype=np.result_type(qb, float))
        g[:, 2, 2] = g[:, 3, 3] = 1.0
        if self.platform is None:
            g[:, 0, 0] = g[:, 1, 1] = 1.0
            return g
        c, s = np.cos(qb[:, 2]), np.sin(qb[:, 2])
        g[:, 0, 0], g[:, 0, 1], g[:, 1, 0], g[:, 1, 1] = c, -s, s, c
        g[:, 0, 3], g[:, 1, 3] = qb[:, 0], qb[:, 1]
        return g

    def _frames(self, qb: NDArray) -> NDArray:
        """World poses (B, nodes, 4, 4) for a batch of configurations qb (B, p)."""
        nbatch, nn = qb.shape[0], len(self.nodes)
        dtype = np.result_type(qb, float)
        theta = np.zeros((nbatch, nn), dtype=dtype) + self._offset
        moving = self._coord >= 0
        theta[:, moving] += qb[:, self._coord[moving]]
        ct, st = np.cos(theta), np.sin(theta)
        ca, sa = np.cos(self._alpha), np.sin(self._alpha)
        g = np.zeros((nbatch, nn, 4, 4), dtype=dtype)
        g[..., 0, 0], g[..., 0, 1], g[..., 0, 3] = ct, -st, self._a
        g[..., 1, 0], g[..., 1, 1], g[..., 1, 2], g[..., 1, 3] = st * ca, ct * ca, -sa, -self._d * sa
        g[..., 2, 0], g[..., 2, 1], g[..., 2, 2], g[..., 2, 3] = st * sa, ct * sa, ca, self._d * ca
        g[..., 3, 3] = 1.0
        if self._mounted.size:
            g[:, self._mounted] = self._pre[self._mounted] @ g[:, self._mounted]
        frames = np.empty_like(g)
        base = self._base(qb)
        for level in self._levels:  # level 0: the roots (on B); every later level has parents
            parents = self._parent[level]
            parent = base[:, None] if parents[0] < 0 else frames[:, parents]
            frames[:, level] = parent @ g[:, level]
        return frames

    def _base_twist(self, qb: NDArray, qd: NDArray) -> tuple[NDArray, NDArray]:
        """(w0, s0), each (B, 3): angular velocity of B and the velocity of B's point at the world origin."""
        nbatch = qb.shape[0]
        dtype = np.result_type(qb, qd, float)
        w0 = np.zeros((nbatch, 3), dtype=dtype)
        s0 = np.zeros((nbatch, 3), dtype=dtype)
        if self.platform is not None:
            w0[:, 2] = qd[2]
            s0[:, 0] = qd[0] + qd[2] * qb[:, 1]
            s0[:, 1] = qd[1] - qd[2] * qb[:, 0]
        return w0, s0

    def _geometry(self, qb: NDArray) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """(rot, org, z, com) of every node for a batch qb (B, p): rotations (B, n, 3, 3), origins,
        joint axes and world COMs (B, n, 3)."""
        frames = self._frames(qb)
        rot, org = frames[..., :3, :3], frames[..., :3, 3]
        com = np.einsum("bnij,nj->bni", rot, self._com) + org
        return rot, org, rot[..., 2], com

    def _jacobians(self, qb: NDArray, geometry=None) -> tuple[NDArray, NDArray]:
        """(Jv, Jw): COM velocity and angular-velocity Jacobians (B, nodes, 3, p), world axes.

        Joint j contributes, to every body it supports, the spatial column
        (z_j, o_j x z_j): angular velocity z_j and the velocity o_j x z_j of the
        body point at the world origin; a COM then moves with ``s + w x c``.
        """
        rot, org, z, com = self._geometry(qb) if geometry is None else geometry
        nbatch, nn = z.shape[:2]
        dtype = np.result_type(z, float)
        jw = np.zeros((nbatch, nn, 3, self.n_coordinates), dtype=dtype)
        js = np.zeros_like(jw)
        oz = np.cross(org, z)
        for nodes, cols in self._column_groups:  # a gather per group (the coupled fingers add a second)
            sup = self._support[:, nodes][None, :, None, :]
            jw[..., cols] += sup * np.swapaxes(z[:, nodes], 1, 2)[:, None]
            js[..., cols] += sup * np.swapaxes(oz[:, nodes], 1, 2)[:, None]
        if self.platform is not None:
            jw[:, :, 2, 2] += 1.0
            js[:, :, 0, 0] += 1.0
            js[:, :, 1, 1] += 1.0
            js[:, :, 0, 2] += qb[:, 1, None]
            js[:, :, 1, 2] -= qb[:, 0, None]
        jv = js + np.cross(jw, com[..., None], axisa=2, axisb=2, axisc=2)
        return jv, jw

    def _mass_matrices(self, qb: NDArray) -> NDArray:
        geometry = self._geometry(qb)
        jv, jw = self._jacobians(qb, geometry)
        rot = geometry[0]
        inertia = np.einsum("bnij,njk,bnlk->bnil", rot, self._inertia, rot)
        # einsum, not matmul: no multi-threaded BLAS for these small products
        jm = jv * np.sqrt(self._mass)[None, :, None, None]
        m = np.einsum("bnik,bnil->bkl", jm, jm)
        m += np.einsum("bnik,bnil->bkl", jw, np.einsum("bnij,bnjl->bnil", inertia, jw))
        return m

    def _twists(self, qb: NDArray, z: NDArray, org: NDArray, qd: NDArray) -> tuple[NDArray, NDArray]:
        """(w, s), each (B, nodes, 3): angular velocity of each body and the velocity of its
        point at the world origin, by the tree recursion ``(w, s)_i = (w, s)_parent + rate_i (z_i, o_i x z_i)``."""
        rate = self._P @ qd
        w0, s0 = self._base_twist(qb, qd)
        local = rate[None, :, None] * np.concatenate((z, np.cross(org, z)), axis=2)
        base = np.concatenate((w0, s0), axis=1)[:, None, :]
        tw = np.empty(local.shape, dtype=np.result_type(local, base))
        for level in self._levels:
            parents = self._parent[level]
            tw[:, level] = (base if parents[0] < 0 else tw[:, parents]) + local[:, level]
        return tw[..., :3], tw[..., 3:]

    def _lagrangians(self, qb: NDArray, qd: NDArray) -> NDArray:
        """L = T - V for a batch of configurations (B, p) at one real velocity qd (p,)."""
        rot, org, z, com = self._geometry(qb)
        w, s = self._twists(qb, z, org, qd)
        v = s + np.cross(w, com)
        wl = np.einsum("bnji,bnj->bni", rot, w)  # body-frame angular velocity R^T w
        kinetic = 0.5 * (np.einsum("n,bni,bni->b", self._mass, v, v)
                         + np.einsum("bni,nij,bnj->b", wl, self._inertia, wl))
        potential = -np.einsum("n,bni,i->b", self._mass, com, self.gravity_vector)
        return kinetic - potential

    def _momenta(self, qb: NDArray, qd: NDArray) -> NDArray:
        """Generalised momenta dL/dq' = M(q) q' (B, p), as J^T (m v, I w) without forming M."""
        geometry = self._geometry(qb)
        rot, org, z, com = geometry
        jv, jw = self._jacobians(qb, geometry)
        w, s = self._twists(qb, z, org, qd)
        v = s + np.cross(w, com)
        wl = np.einsum("bnji,bnj->bni", rot, w)
        hw = np.einsum("bnij,njk,bnk->bni", rot, self._inertia, wl)  # world angular momentum R I R^T w
        return (np.einsum("n,bnik,bni->bk", self._mass, jv, v)
                + np.einsum("bnik,bni->bk", jw, hw))

    def frames(self, q: ArrayLike) -> NDArray:
        """World poses (nodes, 4, 4) of every node frame (:attr:`nodes` order)."""
        return self._frames(self._vec(q, self.n_coordinates)[None])[0]

    def com_positions(self, q: ArrayLike) -> NDArray:
        """World positions (nodes, 3) of every body's centre of mass."""
        f = self.frames(q)
        return np.einsum("nij,nj->ni", f[:, :3, :3], self._com) + f[:, :3, 3]

    @property
    def node_names(self) -> list[str]:
        """Names of the tree nodes (chassis, wheel_r, wheel_l, then the body joints)."""
        return [j.name for j in self.nodes]

    # ---------------------------------------------------------------- dynamics
    def mass_matrix(self, q: ArrayLike) -> NDArray:
        """Unreduced inertia matrix ``M(q)``, (p, p); accepts complex q."""
        return self._mass_matrices(self._vec(q, self.n_coordinates)[None])[0]

    def mass_matrix_derivative(self, q: ArrayLike) -> NDArray:
        """``D[i, j, k] = dM_ij / dq_k``, (p, p, p), by complex step (exact to rounding)."""
        q = np.asarray(self._vec(q, self.n_coordinates), dtype=float)
        p = self.n_coordinates
        qb = q[None, :] + 1j * _COMPLEX_STEP * np.eye(p)
        return np.moveaxis(self._mass_matrices(qb).imag / _COMPLEX_STEP, 0, -1)

    def coriolis_matrix(self, q: ArrayLike, qdot: ArrayLike) -> NDArray:
        """Christoffel-symbol ``C(q, q')``, (p, p): ``dM/dt - 2C`` is skew-symmetric."""
        qd = np.asarray(self._vec(qdot, self.n_coordinates), dtype=float)
        dm = self.mass_matrix_derivative(q)
        return 0.5 * (np.einsum("ijk,k->ij", dm, qd) + np.einsum("ikj,k->ij", dm, qd)
                      - np.einsum("jki,k->ij", dm, qd))

    def gravity(self, q: ArrayLike) -> NDArray:
        """``F(q) = dV/dq = -sum_b m_b J_v,b^T g``, (p,)."""
        jv, _ = self._jacobians(np.asarray(self._vec(q, self.n_coordinates), dtype=float)[None])
        return -np.einsum("n,nik,i->k", self._mass, jv[0], self.gravity_vector)

    def bias(self, q: ArrayLike, qdot: ArrayLike) -> NDArray:
        """``C(q, q') q' + F(q) = (dM/dt) q' - dL/dq``, (p,), by complex step."""
        q = np.asarray(self._vec(q, self.n_coordinates), dtype=float)
        qd = np.asarray(self._vec(qdot, self.n_coordinates), dtype=float)
        h = _COMPLEX_STEP
        m_dot_qd = self._momenta((q + 1j * h * qd)[None], qd)[0].imag / h
        dl = self._lagrangians(q[None, :] + 1j * h * np.eye(self.n_coordinates), qd).imag / h
        return m_dot_qd - dl

    def kinetic_energy(self, q: ArrayLike, zeta: ArrayLike) -> float:
        """``1/2 q'^T M q'`` with ``q' = S zeta`` [J]."""
        qd = self.qdot(q, zeta)
        return float(0.5 * qd @ self.mass_matrix(np.asarray(q, float)) @ qd)

    def potential_energy(self, q: ArrayLike) -> float:
        """``V = -sum_b m_b g . c_b`` [J] (zero at the world origin)."""
        return float(-(self._mass @ (self.com_positions(np.asarray(q, float)) @ self.gravity_vector)))

    def total_energy(self, q: ArrayLike, zeta: ArrayLike) -> float:
        """Kinetic plus potential energy [J]."""
        return self.kinetic_energy(q, zeta) + self.potential_energy(q)

    # -------------------------------------------------------- constraints
    def A(self, q: ArrayLike) -> NDArray:
        """Constraint matrix (3, p): no lateral slip (3.2), rolling of the right and left wheel."""
        if self.platform is None:
            return np.zeros((0, self.n_coordinates))
        p, phi = self.platform, self._vec(q, self.n_coordinates)[2]
        s, c = np.sin(phi), np.cos(phi)
        a = np.zeros((3, self.n_coordinates), dtype=np.result_type(phi, float))
        a[0, :2] = -s, c
        a[1, :5] = c, s, 0.0, -0.5 * p.r_v, -0.5 * p.r_v
        a[2, 2:5] = 1.0, -p.r_v / p.b_v, p.r_v / p.b_v
        return a

    def A_dot(self, q: ArrayLike, qdot: ArrayLike) -> NDArray:
        """Time derivative of :meth:`A` along ``q'``."""
        ad = np.zeros((3 if self.platform else 0, self.n_coordinates))
        if self.platform is not None:
            phi, w = float(np.asarray(q)[2]), float(np.asarray(qdot)[2])
            s, c = np.sin(phi), np.cos(phi)
            ad[0, :2] = -c * w, -s * w
            ad[1, :2] = -s * w, c * w
        return ad

    def S(self, q: ArrayLike) -> NDArray:
        """Null-space basis ``S(q)`` (p, m) of A: ``S_v`` of (3.28) on [x_c, y_c, phi], identity below."""
        q = self._vec(q, self.n_coordinates)
        if self.platform is None:
            return np.eye(self.n_coordinates)
        p = self.platform
        s = np.zeros((self.n_coordinates, self.n_velocities), dtype=np.result_type(q, float))
        h, k = 0.5 * p.r_v, p.r_v / p.b_v
        c, sn = np.cos(q[2]), np.sin(q[2])
        s[0, :2] = h * c
        s[1, :2] = h * sn
        s[2, :2] = k, -k
        s[3:, :] = np.eye(self.n_velocities)
        return s

    def S_dot(self, q: ArrayLike, zeta: ArrayLike) -> NDArray:
        """Time derivative of :meth:`S` along ``q' = S zeta``."""
        sd = np.zeros((self.n_coordinates, self.n_velocities))
        if self.platform is not None:
            p = self.platform
            zeta = self._vec(zeta, self.n_velocities)
            phi = float(np.asarray(q)[2])
            w = p.r_v / p.b_v * (zeta[0] - zeta[1])
            sd[0, :2] = -0.5 * p.r_v * np.sin(phi) * w
            sd[1, :2] = 0.5 * p.r_v * np.cos(phi) * w
        return sd

    def E(self, q: ArrayLike | None = None) -> NDArray:
        """Input matrix (p, m): wheel torques on the wheel angles, joint torques on the joints."""
        e = np.zeros((self.n_coordinates, self.n_velocities))
        off = self.n_coordinates - self.n_velocities
        e[off:, :] = np.eye(self.n_velocities)
        return e

    def qdot(self, q: ArrayLike, zeta: ArrayLike) -> NDArray:
        """``q' = S(q) zeta`` (3.12)."""
        return self.S(np.asarray(q, dtype=float)) @ np.asarray(self._vec(zeta, self.n_velocities), float)

    def reduced_positions(self, q: ArrayLike) -> NDArray:
        """The integral of zeta: ``[theta_r, theta_l, joint angles]`` (= q without x_c, y_c, phi)."""
        return np.asarray(self._vec(q, self.n_coordinates), dtype=float)[self.n_coordinates - self.n_velocities:]

    def wheel_rates(self, v: ArrayLike, omega: ArrayLike) -> tuple[NDArray, NDArray]:
        """Wheel rates ``(theta_r', theta_l')`` for a forward speed v and yaw rate omega (inverse of (3.28))."""
        p = self._need_platform()
        v, omega = np.asarray(v, dtype=float), np.asarray(omega, dtype=float)
        return (v + 0.5 * p.b_v * omega) / p.r_v, (v - 0.5 * p.b_v * omega) / p.r_v

    def _need_platform(self) -> PlatformParams:
        if self.platform is None:
            raise ElaborationError("this model has no platform (platform=False)")
        return self.platform

    # ------------------------------------------------------- reduced dynamics
    def reduced_mass_matrix(self, q: ArrayLike) -> NDArray:
        """``M_bar = S^T M S``, (m, m), symmetric positive definite (Property 3.1)."""
        q = np.asarray(self._vec(q, self.n_coordinates), dtype=float)
        s = self.S(q)
        return s.T @ self.mass_matrix(q) @ s

    def reduced_coriolis_matrix(self, q: ArrayLike, zeta: ArrayLike) -> NDArray:
        """``C_bar = S^T C(q, S zeta) S + S^T M S'``, (m, m) (Property 3.2)."""
        q = np.asarray(self._vec(q, self.n_coordinates), dtype=float)
        s = self.S(q)
        c = self.coriolis_matrix(q, s @ np.asarray(zeta, dtype=float))
        return s.T @ c @ s + s.T @ self.mass_matrix(q) @ self.S_dot(q, zeta)

    def reduced_gravity(self, q: ArrayLike) -> NDArray:
        """``F_bar = S^T F``, (m,)."""
        q = np.asarray(self._vec(q, self.n_coordinates), dtype=float)
        return self.S(q).T @ self.gravity(q)

    def reduced_input_matrix(self, q: ArrayLike | None = None) -> NDArray:
        """``E_bar = S^T E``, (m, m); the identity for this robot."""
        q = np.zeros(self.n_coordinates) if q is None else np.asarray(q, dtype=float)
        return self.S(q).T @ self.E(q)

    def reduced_bias(self, q: ArrayLike, zeta: ArrayLike) -> NDArray:
        """``C_bar zeta + F_bar = S^T (M S' zeta + C q' q' + F)``, (m,): ``M_bar zeta' + this = E_bar tau``."""
        q = np.asarray(self._vec(q, self.n_coordinates), dtype=float)
        zeta = np.asarray(self._vec(zeta, self.n_velocities), dtype=float)
        s = self.S(q)
        qd = s @ zeta
        return s.T @ (self.mass_matrix(q) @ (self.S_dot(q, zeta) @ zeta) + self.bias(q, qd))

    def forward_dynamics(self, q: ArrayLike, zeta: ArrayLike, tau: ArrayLike) -> NDArray:
        """``zeta' = M_bar^-1 (E_bar tau - C_bar zeta - F_bar)``, (m,)."""
        q = np.asarray(self._vec(q, self.n_coordinates), dtype=float)
        zeta = np.asarray(self._vec(zeta, self.n_velocities), dtype=float)
        tau = np.asarray(self._vec(tau, self.n_velocities), dtype=float)
        s = self.S(q)
        m = self.mass_matrix(q)
        rhs = s.T @ (self.E(q) @ tau - m @ (self.S_dot(q, zeta) @ zeta) - self.bias(q, s @ zeta))
        return np.linalg.solve(s.T @ m @ s, rhs)

    def inverse_dynamics(self, q: ArrayLike, zeta: ArrayLike, zeta_dot: ArrayLike) -> NDArray:
        """``tau = E_bar^-1 (M_bar zeta' + C_bar zeta + F_bar)``, (m,)."""
        zd = np.asarray(self._vec(zeta_dot, self.n_velocities), dtype=float)
        rhs = self.reduced_mass_matrix(q) @ zd + self.reduced_bias(q, zeta)
        return np.linalg.solve(self.reduced_input_matrix(q), rhs)

    def constraint_force(self, q: ArrayLike, zeta: ArrayLike, tau: ArrayLike) -> NDArray:
        """``lambda`` (3,) of (3.9) from the reduction: ``A^T lambda = E tau - C q' - F - M q''``.

        ``q'' = S zeta' + S' zeta`` (3.13).  ``lambda[0]`` is the lateral force of (3.2) [N],
        ``lambda[1:]`` belong to the rolling rows.  Solved by least squares (exact: the
        residual lies in range(A^T)).
        """
        q = np.asarray(self._vec(q, self.n_coordinates), dtype=float)
        zeta = np.asarray(self._vec(zeta, self.n_velocities), dtype=float)
        self._need_platform()
        s = self.S(q)
        qd = s @ zeta
        qdd = s @ self.forward_dynamics(q, zeta, tau) + self.S_dot(q, zeta) @ zeta
        r = self.E(q) @ np.asarray(tau, float) - self.bias(q, qd) - self.mass_matrix(q) @ qdd
        a = self.A(q)
        return np.linalg.solve(a @ a.T, a @ r)

    def kkt_forward(self, q: ArrayLike, qdot: ArrayLike, tau: ArrayLike) -> tuple[NDArray, NDArray]:
        """The unreduced system ``[M A^T; A 0] [q''; lambda] = [E tau - C q' - F; -A' q']``."""
        q = np.asarray(self._vec(q, self.n_coordinates), dtype=float)
        qd = np.asarray(self._vec(qdot, self.n_coordinates), dtype=float)
        m, a = self.mass_matrix(q), self.A(q)
        p, nc = self.n_coordinates, a.shape[0]
        k = np.zeros((p + nc, p + nc))
        k[:p, :p], k[:p, p:], k[p:, :p] = m, a.T, a
        rhs = np.concatenate([self.E(q) @ np.asarray(tau, float) - self.bias(q, qd),
                              -self.A_dot(q, qd) @ qd])
        sol = np.linalg.solve(k, rhs)
        return sol[:p], sol[p:]

    def computed_torque(self, q: ArrayLike, zeta: ArrayLike, q_d: ArrayLike, qd_d: ArrayLike,
                        qdd_d: ArrayLike, kp: float | ArrayLike, kd: float | ArrayLike) -> NDArray:
        """Computed-torque law (3.106): ``M_bar (zeta_d' + kd e' + kp e) + C_bar zeta + F_bar = E_bar tau``.

        Parameters
        ----------
        q, zeta : array_like, shapes (p,), (m,)
            Measured state.
        q_d : array_like, shape (m,)
            Desired reduced positions ``[theta_r, theta_l, joint angles]`` (the integral
            of zeta, :meth:`reduced_positions`); ``e = q_d - reduced_positions(q)``.
        qd_d, qdd_d : array_like, shape (m,)
            Desired zeta and zeta'; ``e' = qd_d - zeta``.
        kp, kd : float, shape (m,) or (m, m)
            Position and velocity gains.
        """
        m = self.n_velocities
        zeta = np.asarray(self._vec(zeta, m), dtype=float)
        e = np.asarray(q_d, dtype=float) - self.reduced_positions(q)
        e_dot = np.asarray(qd_d, dtype=float) - zeta
        v = np.asarray(qdd_d, dtype=float) + _gain(kd, m) @ e_dot + _gain(kp, m) @ e
        return self.inverse_dynamics(q, zeta, v)

    # ------------------------------------------------------------- simulation
    def rhs(self, t: float, state: NDArray, tau_fn: TorqueFunction | None = None) -> NDArray:
        """``d/dt [q, zeta] = [S zeta, zeta']``; ``tau_fn(t, q, zeta)`` (zero when None)."""
        p = self.n_coordinates
        q, zeta = state[:p], state[p:]
        tau = np.zeros(self.n_velocities) if tau_fn is None else np.asarray(tau_fn(t, q, zeta), float)
        return np.concatenate((self.qdot(q, zeta), self.forward_dynamics(q, zeta, tau)))

    def simulate(self, t_span: tuple[float, float], q0: ArrayLike | None = None,
                 zeta0: ArrayLike | None = None, tau_fn: TorqueFunction | None = None, *,
                 t_eval: ArrayLike | None = None, method: str = "DOP853",
                 rtol: float = 1e-10, atol: float = 1e-12,
                 solver_options: Mapping[str, Any] | None = None) -> MobileSimulation:
        """Integrate ``[q, zeta]`` with ``scipy.integrate.solve_ivp``.

        Parameters
        ----------
        t_span : (float, float)
        q0, zeta0 : array_like, optional
            Initial state; rest at q = 0 when omitted.
        tau_fn : callable ``tau_fn(t, q, zeta) -> tau`` (m,), optional
            Inputs in :attr:`input_names` order; zero when omitted.
        t_eval, method, rtol, atol, solver_options
            Passed to ``solve_ivp``.

        Raises
        ------
        bondgraph.errors.SimulationError
            If the integrator fails.
        """
        p, m = self.n_coordinates, self.n_velocities
        q0 = np.zeros(p) if q0 is None else np.asarray(self._vec(q0, p), float)
        zeta0 = np.zeros(m) if zeta0 is None else np.asarray(self._vec(zeta0, m), float)
        sol = solve_ivp(lambda t, y: self.rhs(t, y, tau_fn), t_span, np.concatenate((q0, zeta0)),
                        method=method, rtol=rtol, atol=atol, t_eval=t_eval, **dict(solver_options or {}))
        if not sol.success:
            raise SimulationError(f"solve_ivp failed for model {self.name!r}: {sol.message}")
        return MobileSimulation(t=sol.t, q=sol.y[:p].T, zeta=sol.y[p:].T,
                                coordinate_names=list(self.coordinate_names),
                                velocity_names=list(self.velocity_names),
                                platform=self.platform, solution=sol)


def _planar_from(table: Mapping[str, Any]) -> dict[str, float]:
    from .platform import _planar

    return _planar(dict(table))
