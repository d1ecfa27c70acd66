"""Lagrange (Euler–Lagrange) dynamics of MDH chains and trees.

The independent reference model for the bond-graph engine: numpy and scipy
only, nothing from the bond-graph stages.

In
    A model dictionary (the schema of ``library/data/finger.json``, see
    ``docs/reference_model.md``) or its JSON file, or :class:`MDHJoint` and
    :class:`RigidBody` lists directly.
Out
    The terms of ``M(q) qdd + C(q, qd) qd + G(q) = tau`` (thesis (3.43)),
    inverse and forward dynamics, energies, the computed-torque law (3.106)
    and :class:`LagrangeSimulation` results from ``scipy.integrate.solve_ivp``.

Method (thesis 3.1.3.2, written with geometric Jacobians instead of the
``tr(U I U^T)`` form of (3.40), which is the same quadratic form)::

    M(q)  = sum_i  m_i J_v,i^T J_v,i + J_w,i^T R_i I_i R_i^T J_w,i
    V(q)  = -sum_i m_i g . p_c,i(q),         G = dV/dq = -sum_i m_i J_v,i^T g
    C_ij  = sum_k 1/2 (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i) qd_k   (Christoffel)

``dM/dq`` is obtained by complex-step differentiation of :meth:`mass_matrix`
(``Im M(q + i h e_k) / h`` with ``h = 1e-30``), which is exact to rounding.
Friction, motor inertia and disturbances of (3.34)/(3.43) are not modelled.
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

from .mdh import Kinematics, MDHJoint, forward_kinematics, mount_transform, validate_joints

__all__ = [
    "RigidBody",
    "LagrangeModel",
    "LagrangeSimulation",
    "random_chain",
    "load_model_dict",
]

_COMPLEX_STEP = 1e-30
TorqueFunction = Callable[[float, NDArray, NDArray], ArrayLike]


@dataclass(frozen=True)
class RigidBody:
    """Inertial parameters of one link.

    Parameters
    ----------
    mass : float
        Mass [kg], > 0.
    com : numpy.ndarray, shape (3,)
        Centre of mass in the link's own MDH frame [m].
    inertia : numpy.ndarray, shape (3, 3)
        Inertia tensor about the centre of mass, axes of the link's MDH
        frame [kg m^2]; symmetric positive semi-definite.
    """

    mass: float
    com: NDArray
    inertia: NDArray


@dataclass
class LagrangeSimulation:
    """Trajectory returned by :meth:`LagrangeModel.simulate`.

    Attributes
    ----------
    t : numpy.ndarray, shape (N,)
        Time [s].
    q, qd : numpy.ndarray, shape (N, n)
        Joint angles [rad] and rates [rad/s].
    names : list of str
        Joint names, used for the signal names ``q_<name>`` and ``qd_<name>``.
    solution : scipy OdeResult
        The raw ``solve_ivp`` result (``.sol`` is set when ``dense_output`` was requested).
    """

    t: NDArray
    q: NDArray
    qd: NDArray
    names: list[str]
    solution: Any = field(repr=False, default=None)

    def signals(self) -> dict[str, NDArray]:
        """Every signal by name: ``time``, ``q_<joint>``, ``qd_<joint>``."""
        out: dict[str, NDArray] = {"time": self.t}
        for k, name in enumerate(self.names):
            out[f"q_{name}"] = self.q[:, k]
        for k, name in enumerate(self.names):
            out[f"qd_{name}"] = self.qd[:, k]
        return out


def load_model_dict(path: str | Path) -> dict[str, Any]:
    """Read a model JSON file (schema of ``library/data/finger.json``)."""
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)


def _joint_from_dict(entry: Mapping[str, Any], index: int, default_parent: int) -> MDHJoint:
    mount = entry.get("mount")
    return MDHJoint(
        alpha=float(entry.get("alpha", 0.0)),
        a=float(entry.get("a", 0.0)),
        d=float(entry.get("d", 0.0)),
        theta_offset=float(entry.get("theta_offset", 0.0)),
        parent=int(entry.get("parent", default_parent)),
        name=str(entry.get("name", f"q{index + 1}")),
        pre=None if mount is None else mount_transform(mount["R"], mount["p"]),
    )


class LagrangeModel:
    """Rigid multibody tree of revolute MDH joints, dynamics by Lagrange.

    Parameters
    ----------
    joints : sequence of MDHJoint
        Kinematic tree, parents before children; joint ``i`` carries body ``i``.
    bodies : sequence of RigidBody
        One per joint.
    gravity : array_like, shape (3,)
        Gravitational acceleration in the world frame [m/s^2].
    base_transform : array_like, shape (4, 4), optional
        Constant pose of MDH frame 0 in the world frame.
    tip : MDHJoint, optional
        Fixed tip frame on body ``tip.parent``, used by :meth:`tip_pose`.
    name : str
        Model name.

    Raises
    ------
    bondgraph.errors.ElaborationError
        Listing every inconsistent parameter at once.
    """

    def __init__(self, joints: Sequence[MDHJoint], bodies: Sequence[RigidBody], *,
                 gravity: ArrayLike = (0.0, 0.0, -9.81),
                 base_transform: ArrayLike | None = None,
                 tip: MDHJoint | None = None, name: str = "") -> None:
        self.joints = tuple(joints)
        self.bodies = tuple(bodies)
        self.gravity_vector = np.asarray(gravity, dtype=float).reshape(3)
        self.base_transform = (None if base_transform is None
                               else np.asarray(base_transform, dtype=float).reshape(4, 4))
        self.tip = tip
        self.name = name
        self._check()
        self._coms = np.array([b.com for b in self.bodies], dtype=float).reshape(-1, 3)

    # ------------------------------------------------------------------ setup
    def _check(self) -> None:
        validate_joints(self.joints)
        diags: list[Diagnostic] = []
        if len(self.bodies) != len(self.joints):
            diags.append(Diagnostic(
                f"{len(self.joints)} joints but {len(self.bodies)} bodies"))
        for i, b in enumerate(self.bodies):
            label = self.joints[i].name if i < len(self.joints) else f"body {i}"
            inertia = np.asarray(b.inertia, dtype=float)
            if not (np.isfinite(b.mass) and b.mass > 0):
                diags.append(Diagnostic(f"{label}: mass must be > 0, got {b.mass}", path=label))
            if np.asarray(b.com).shape != (3,):
                diags.append(Diagnostic(f"{label}: com must have 3 components", path=label))
            if inertia.shape != (3, 3):
                diags.append(Diagnostic(f"{label}: inertia must be 3x3", path=label))
                continue
            scale = max(np.abs(inertia).max(), 1e-300)
            if np.abs(inertia - inertia.T).max() > 1e-12 * scale:
                diags.append(Diagnostic(f"{label}: inertia is not symmetric", path=label))
            elif np.linalg.eigvalsh(inertia).min() < -1e-12 * scale:
                diags.append(Diagnostic(f"{label}: inertia is not positive semi-definite",
                                        path=label))
        if self.base_transform is not None:
            r = self.base_transform[:3, :3]
            if np.abs(r.T @ r - np.eye(3)).max() > 1e-9 or np.linalg.det(r) < 0:
                diags.append(Diagnostic("base_transform rotation is not a proper rotation"))
        if self.tip is not None and not (-1 <= self.tip.parent < len(self.joints)):
            diags.append(Diagnostic(f"tip parent {self.tip.parent} is not a joint index"))
        if diags:
            raise ElaborationError(diagnostics=diags)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> LagrangeModel:
        """Build a model from the JSON schema of ``library/data/finger.json``.

        Missing ``parent`` means the previous joint (a serial chain); missing
        ``alpha``/``a``/``d``/``theta_offset``/``com`` mean zero; missing
        ``gravity`` means ``[0, 0, -9.81]``.  An optional row field
        ``mount: {R, p}`` is a constant transform applied before the row's MDH
        transform (:attr:`MDHJoint.pre`).
        """
        try:
            entries = list(data["joints"])
        except (KeyError, TypeError) as exc:
            raise ElaborationError("model dictionary needs a 'joints' list") from exc
        diags: list[Diagnostic] = []
        joints: list[MDHJoint] = []
        bodies: list[RigidBody] = []
        for i, entry in enumerate(entries):
            try:
                joints.append(_joint_from_dict(entry, i, i - 1))
                bodies.append(RigidBody(
                    mass=float(entry["mass"]),
                    com=np.asarray(entry.get("com", (0.0, 0.0, 0.0)), dtype=float),
                    inertia=np.asarray(entry["inertia"], dtype=float),
                ))
            except (KeyError, TypeError, ValueError) as exc:
                diags.append(Diagnostic(f"joint {i}: bad or missing field ({exc})",
                                        path=f"joints[{i}]"))
        tip = None
        if data.get("tip") is not None:
            try:
                tip = _joint_from_dict(data["tip"], len(entries), len(entries) - 1)
            except (TypeError, ValueError) as exc:
                diags.append(Diagnostic(f"tip: bad field ({exc})", path="tip"))
        if diags:
            raise ElaborationError(diagnostics=diags)
        return cls(joints, bodies,
                   gravity=data.get("gravity", (0.0, 0.0, -9.81)),
                   base_transform=data.get("base_transform"),
                   tip=tip, name=str(data.get("name", "")))

    @classmethod
    def from_json(cls, path: str | Path) -> LagrangeModel:
        """Build a model from a JSON file (see :meth:`from_dict`)."""
        return cls.from_dict(load_model_dict(path))

    # ------------------------------------------------------------- kinematics
    @property
    def n(self) -> int:
        """Number of joints (degrees of freedom)."""
        return len(self.joints)

    @property
    def joint_names(self) -> list[str]:
        return [j.name or f"q{i + 1}" for i, j in enumerate(self.joints)]

    def kinematics(self, q: ArrayLike) -> Kinematics:
        """Frames, COMs and tip in the world frame (see :func:`forward_kinematics`)."""
        return forward_kinematics(self.joints, self._vec(q), base_transform=self.base_transform,
                                  coms=self._coms, tip=self.tip)

    def tip_pose(self, q: ArrayLike) -> NDArray:
        """World pose (4, 4) of the tip frame."""
        if self.tip is None:
            raise ElaborationError(f"model {self.name!r} has no tip")
        return self.kinematics(q).tip

    def _vec(self, x: ArrayLike) -> NDArray:
        x = np.asarray(x)
        if x.shape != (self.n,):
            raise ValueError(f"expected a vector of length {self.n}, got shape {x.shape}")
        return x

    # --------------------------------------------------------------- dynamics
    def mass_matrix(self, q: ArrayLike) -> NDArray:
        """Joint-space inertia matrix ``M(q)``, shape (n, n), symmetric positive definite.

        Accepts complex ``q`` (complex-step differentiation).
        """
        kin = self.kinematics(q)
        m_mat = np.zeros((self.n, self.n), dtype=kin.frames.dtype)
        for i, body in enumerate(self.bodies):
            jv, jw = kin.jacobian(i, kin.coms[i])
            rot = kin.frames[i, :3, :3]
            inertia_world = rot @ body.inertia @ rot.T
            m_mat += body.mass * (jv.T @ jv) + jw.T @ inertia_world @ jw
        return m_mat

    def mass_matrix_derivative(self, q: ArrayLike) -> NDArray:
        """Partial derivatives ``D[i, j, k] = dM_ij / dq_k``, shape (n, n, n).

        Computed by complex step, exact to rounding.
        """
        q = np.asarray(self._vec(q), dtype=float)
        dm = np.zeros((self.n, self.n, self.n))
        for k in range(self.n):
            qc = q.astype(complex)
            qc[k] += 1j * _COMPLEX_STEP
            dm[:, :, k] = self.mass_matrix(qc).imag / _COMPLEX_STEP
        return dm

    def coriolis_matrix(self, q: ArrayLike, qd: ArrayLike) -> NDArray:
        """Christoffel-symbol Coriolis/centrifugal matrix ``C(q, qd)``, shape (n, n).

        With this choice ``dM/dt - 2 C`` is skew-symmetric (thesis Property 3.2).
        """
        qd = np.asarray(self._vec(qd), dtype=float)
        dm = self.mass_matrix_derivative(q)
        return 0.5 * (np.einsum("ijk,k->ij", dm, qd)
                      + np.einsum("ikj,k->ij", dm, qd)
                      - np.einsum("jki,k->ij", dm, qd))

    def coriolis(self, q: ArrayLike, qd: ArrayLike) -> NDArray:
        """Coriolis and centrifugal torques ``C(q, qd) qd``, shape (n,)."""
        return self.coriolis_matrix(q, qd) @ np.asarray(qd, dtype=float)

    def mass_matrix_rate(self, q: ArrayLike, qd: ArrayLike) -> NDArray:
        """Time derivative ``dM/dt = sum_k dM/dq_k qd_k``, shape (n, n)."""
        return self.mass_matrix_derivative(q) @ np.asarray(self._vec(qd), dtype=float)

    def gravity(self, q: ArrayLike) -> NDArray:
        """Gravity torques ``G(q) = dV/dq = -sum_i m_i J_v,i^T g``, shape (n,).

        The gravity vector itself is :attr:`gravity_vector` (world frame).
        """
        kin = self.kinematics(q)
        g_vec = np.zeros(self.n, dtype=kin.frames.dtype)
        for i, body in enumerate(self.bodies):
            jv, _ = kin.jacobian(i, kin.coms[i])
            g_vec -= body.mass * (jv.T @ self.gravity_vector)
        return g_vec

    def potential_energy(self, q: ArrayLike) -> float:
        """Gravitational potential ``V(q) = -sum_i m_i g . p_c,i`` [J] (zero at the world origin)."""
        kin = self.kinematics(q)
        masses = np.array([b.mass for b in self.bodies])
        return float(-(masses @ (kin.coms @ self.gravity_vector)).real)

    def kinetic_energy(self, q: ArrayLike, qd: ArrayLike) -> float:
        """Kinetic energy ``1/2 qd^T M(q) qd`` [J]."""
        qd = np.asarray(self._vec(qd), dtype=float)
        return float(0.5 * qd @ self.mass_matrix(q) @ qd)

    def total_energy(self, q: ArrayLike, qd: ArrayLike) -> float:
        """Kinetic plus potential energy [J]."""
        return self.kinetic_energy(q, qd) + self.potential_energy(q)

    def inverse_dynamics(self, q: ArrayLike, qd: ArrayLike, qdd: ArrayLike) -> NDArray:
        """Joint torques ``tau = M qdd + C qd + G``, shape (n,)."""
        q = np.asarray(self._vec(q), dtype=float)
        qdd = np.asarray(self._vec(qdd), dtype=float)
        return self.mass_matrix(q) @ qdd + self.coriolis(q, qd) + self.gravity(q)

    def forward_dynamics(self, q: ArrayLike, qd: ArrayLike, tau: ArrayLike) -> NDArray:
        """Joint accelerations ``qdd = M^-1 (tau - C qd - G)``, shape (n,)."""
        q = np.asarray(self._vec(q), dtype=float)
        tau = np.asarray(self._vec(tau), dtype=float)
        rhs = tau - self.coriolis(q, qd) - self.gravity(q)
        return np.linalg.solve(self.mass_matrix(q), rhs)

    def computed_torque(self, q: ArrayLike, qd: ArrayLike, q_des: ArrayLike,
                        qd_des: ArrayLike, qdd_des: ArrayLike,
                        kp: float | ArrayLike, kv: float | ArrayLike) -> NDArray:
        """Computed-torque control law, thesis (3.106) with ``S = E = I``.

        ``tau = M(q) (qdd_des + kv (qd_des - qd) + kp (q_des - q)) + C(q, qd) qd + G(q)``

        Parameters
        ----------
        q, qd : array_like, shape (n,)
            Measured joint angles and rates.
        q_des, qd_des, qdd_des : array_like, shape (n,)
            Desired trajectory.
        kp, kv : float, shape (n,) or shape (n, n)
            Position and velocity gains (scalar, diagonal or full matrix).

        Returns
        -------
        numpy.ndarray, shape (n,)
        """
        q = np.asarray(self._vec(q), dtype=float)
        qd = np.asarray(self._vec(qd), dtype=float)
        e = np.asarray(q_des, dtype=float) - q
        e_dot = np.asarray(qd_des, dtype=float) - qd
        v = (np.asarray(qdd_des, dtype=float) + _gain(kv, self.n) @ e_dot
             + _gain(kp, self.n) @ e)
        return self.mass_matrix(q) @ v + self.coriolis(q, qd) + self.gravity(q)

    # ------------------------------------------------------------- simulation
    def simulate(self, t_span: tuple[float, float], q0: ArrayLike, qd0: ArrayLike,
                 tau_fn: TorqueFunction | None = None, *,
                 t_eval: ArrayLike | None = None, method: str = "DOP853",
                 rtol: float = 1e-10, atol: float = 1e-12,
                 solver_options: Mapping[str, Any] | None = None) -> LagrangeSimulation:
        """Integrate the equations of motion with ``scipy.integrate.solve_ivp``.

        Parameters
        ----------
        t_span : (float, float)
            Start and end time [s].
        q0, qd0 : array_like, shape (n,)
            Initial state.
        tau_fn : callable ``tau_fn(t, q, qd) -> tau``, optional
            Joint torques; zero (free motion) when omitted.
        t_eval : array_like, optional
            Output times; the solver's own steps when omitted.
        method, rtol, atol : str, float, float
            Passed to ``solve_ivp``.
        solver_options : mapping, optional
            Further ``solve_ivp`` keywords (e.g. ``dense_output``, ``events``);
            the state vector is ``y = [q, qd]``.

        Returns
        -------
        LagrangeSimulation

        Raises
        ------
        bondgraph.errors.SimulationError
            If the integrator fails.
        """
        n = self.n
        zeros = np.zeros(n)

        def rhs(t: float, y: NDArray) -> NDArray:
            q, qd = y[:n], y[n:]
            tau = zeros if tau_fn is None else np.asarray(tau_fn(t, q, qd), dtype=float)
            return np.concatenate((qd, self.forward_dynamics(q, qd, tau)))

        y0 = np.concatenate((np.asarray(self._vec(q0), float), np.asarray(self._vec(qd0), float)))
        sol = solve_ivp(rhs, t_span, y0, method=method, rtol=rtol, atol=atol,
                        t_eval=t_eval, **dict(solver_options or {}))
        if not sol.success:
            raise SimulationError(f"solve_ivp failed for model {self.name!r}: {sol.message}")
        return LagrangeSimulation(t=sol.t, q=sol.y[:n].T, qd=sol.y[n:].T,
                                  names=self.joint_names, solution=sol)


def _gain(k: float | ArrayLike, n: int) -> NDArray:
    k = np.asarray(k, dtype=float)
    if k.ndim == 0:
        return float(k) * np.eye(n)
    if k.ndim == 1:
        return np.diag(k)
    return k


def _random_rotation(rng: np.random.Generator) -> NDArray:
    quat = rng.normal(size=4)
    w, x, y, z = quat / np.linalg.norm(quat)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def random_chain(n: int, seed: int, *, tree: bool = False,
                 base_transform: bool = False,
                 gravity: Sequence[float] = (0.0, 0.0, -9.81)) -> dict[str, Any]:
    """A random model dictionary in the schema of ``finger.json``.

    Parameters
    ----------
    n : int
        Number of revolute joints.
    seed : int
        Seed of ``numpy.random.default_rng``; the same seed gives the same model.
    tree : bool
        If True, each joint ``i > 0`` gets a random parent among ``-1 .. i-1``
        (joint 0 is always on the base); otherwise a serial chain.
    base_transform : bool
        If True, add a random constant ``base_transform``.
    gravity : sequence of 3 floats
        Gravity in the world frame [m/s^2].

    Returns
    -------
    dict
        With ``alpha`` in [-pi, pi], ``a`` in [0.02, 0.3] m, ``d`` in
        [-0.1, 0.1] m, ``theta_offset`` in [-pi, pi], masses in [0.2, 3] kg,
        COMs with every component in [-0.1, 0.1] m and ``|y|, |z| >= 0.01`` m
        (off the x axis), and full inertia tensors ``R diag(I1, I2, I3) R^T``
        with principal moments of a physical body (triangle inequality) and
        a random rotation ``R``.
    """
    rng = np.random.default_rng(seed)
    joints = []
    for i in range(n):
        mass = float(rng.uniform(0.2, 3.0))
        # principal moments from second moments of a mass distribution:
        # I1 = m (s2 + s3), ... satisfies the triangle inequality.
        s = rng.uniform(0.2e-3, 5e-3, size=3)
        principal = mass * np.array([s[1] + s[2], s[0] + s[2], s[0] + s[1]])
        rot = _random_rotation(rng)
        inertia = rot @ np.diag(principal) @ rot.T
        inertia = 0.5 * (inertia + inertia.T)
        com = rng.uniform(-0.1, 0.1, size=3)
        for k in (1, 2):
            if abs(com[k]) < 0.01:
                com[k] = np.copysign(0.01 + abs(com[k]), com[k] if com[k] != 0 else 1.0)
        parent = i - 1
        if tree and i > 0:
            parent = int(rng.integers(-1, i))
        joints.append({
            "name": f"q{i + 1}",
            "parent": parent,
            "alpha": float(rng.uniform(-np.pi, np.pi)),
            "a": float(rng.uniform(0.02, 0.3)),
            "d": float(rng.uniform(-0.1, 0.1)),
            "theta_offset": float(rng.uniform(-np.pi, np.pi)),
            "mass": mass,
            "com": com.tolist(),
            "inertia": inertia.tolist(),
        })
    data: dict[str, Any] = {
        "name": f"random_{'tree' if tree else 'chain'}_{n}_seed{seed}",
        "source": "bondgraph.reference.lagrange.random_chain",
        "gravity": [float(x) for x in gravity],
        "joints": joints,
        "tip": {"parent": n - 1, "alpha": 0.0, "a": float(rng.uniform(0.02, 0.3)),
                "d": 0.0, "theta_offset": 0.0},
    }
    if base_transform:
        t = np.eye(4)
        t[:3, :3] = _random_rotation(rng)
        t[:3, 3] = rng.uniform(-0.5, 0.5, size=3)
        data["base_transform"] = t.tolist()
    return data
