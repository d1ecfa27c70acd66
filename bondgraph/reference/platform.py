"""Lagrange reference for the differential-drive platform (thesis 3.1.2.1, 3.1.3.1).

numpy/scipy only; no bond-graph code.  Generalised coordinates

    q = [x, y, phi, theta_r, theta_l]

where (x, y) is the midpoint of the driving-wheel axle in the world frame,
phi the heading and theta_r, theta_l the wheel angles.  The thesis puts the
centre of mass on the axle ((3.1) constrains the COM velocity itself), which
is the default ``d = 0``; ``d`` is an optional forward offset of the chassis
COM from the axle, used by the tests to make Property 3.2 non-trivial.

Kinetic energy (3.26) with the wheel masses at +-b_v/2 on the axle:

    K = 1/2 m |v_com|^2 + 1/2 I_phi phi'^2 + 1/2 I_w (theta_r'^2 + theta_l'^2)

with m = m_c + 2 m_w and I_phi = I_c + m_w b_v^2 / 2 (the ``(m_w b_v^2)/2 + I_c``
of the thesis's M_v listing).  Three constraints A(q) q' = 0: no lateral
slip (3.2) and rolling of each wheel, whose null space gives (3.28):
q' = S(q) zeta, zeta = [theta_r', theta_l'].  The wheel torques act on the
wheel angles, E = [0; I_2], so E_bar = S^T E = I_2, which equals the thesis's
S_v^T E_v with E_v from (3.27).

Sign convention of (3.19): M q'' + C q' + A^T lambda = E tau.

Parameters: ``PlatformParams()`` reads the ``platform`` table of
``library/data/robot.json`` (the table the .bg platform reads);
``PlatformParams.from_robot(path, **overrides)`` another file or single fields.
The whole robot on this platform is :mod:`.mobile`.

With d = 0, M is constant, C = 0 and S^T M S' = 0, so C_bar = 0.  The Cv
listing printed in 3.1.3.1 has all four entries equal and non-zero; it is
symmetric, so it would violate Property 3.2 (M_bar is constant); this
reference does not reproduce it.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bondgraph.errors import ElaborationError

from ..resources import library_dir

__all__ = ["PlatformParams", "Platform", "ROBOT_JSON"]

NQ = 5

#: The robot's parameter table (library/data/robot.json), the single source of the platform numbers.
ROBOT_JSON = library_dir() / "data" / "robot.json"


def _robot_platform(path: str | Path | None = None) -> dict[str, Any]:
    with open(ROBOT_JSON if path is None else path, encoding="utf-8") as fh:
        return json.load(fh)["platform"]


def _planar(table: dict[str, Any]) -> dict[str, float]:
    """The planar parameters of a robot.json ``platform`` table."""
    com = [float(c) for c in table.get("com", (0.0, 0.0, 0.0))]
    if abs(com[1]) > 0.0:
        raise ElaborationError(
            f"platform com {com}: a lateral offset is not supported (only the forward offset d = com[0])")
    inertia = np.asarray(table["I_c"], dtype=float)
    return {"m_c": float(table["m_c"]),
            "I_c": float(inertia[2, 2]) if inertia.ndim == 2 else float(inertia),
            "m_w": float(table["m_w"]), "I_w": float(table["I_w"]),
            "r_v": float(table["r_v"]), "b_v": float(table["b_v"]), "d": com[0]}


_DEFAULT = _planar(_robot_platform())
_SRC = "library/data/robot.json platform"


@dataclass(frozen=True)
class PlatformParams:
    """Platform parameters in SI units, each with its source.

    The defaults are read from ``library/data/robot.json`` (its ``platform``
    table, the table the ``.bg`` platform reads); :meth:`from_robot` reads another
    file.  Only ``I_c[2][2]`` (the yaw inertia) enters the planar motion.
    """

    m_c: float = _DEFAULT["m_c"]
    I_c: float = _DEFAULT["I_c"]
    m_w: float = _DEFAULT["m_w"]
    I_w: float = _DEFAULT["I_w"]
    r_v: float = _DEFAULT["r_v"]
    b_v: float = _DEFAULT["b_v"]
    d: float = _DEFAULT["d"]
    source: dict = field(default_factory=lambda: {
        "m_c": f"{_SRC}.m_c: Table 2.6, 'Lower body' mass (taken as the chassis without wheels)",
        "I_c": f"{_SRC}.I_c[2][2]: Table 2.6, 'Lower body' I_zz = 2.83e7 kg mm^2 = 28.3 kg m^2",
        "m_w": f"{_SRC}.m_w: CHOSEN there (not in the thesis), per driving wheel",
        "I_w": f"{_SRC}.I_w: CHOSEN there (not in the thesis), 1/2 m_w r_v^2 (solid disc)",
        "r_v": f"{_SRC}.r_v: CHOSEN there (not in the thesis), wheel radius",
        "b_v": f"{_SRC}.b_v: CHOSEN there (not in the thesis), distance between driving wheels",
        "d": f"{_SRC}.com[0]: COM on the wheel axle ((3.1) constrains the COM), d = 0",
    })

    @classmethod
    def from_robot(cls, path: str | Path | None = None, **overrides: float) -> PlatformParams:
        """The parameters of the ``platform`` table of a robot.json file (default: the bundled one).

        ``overrides`` replace single fields, e.g. ``d=0.15``.

        Raises
        ------
        bondgraph.errors.ElaborationError
            If the chassis COM has a lateral offset (not representable by ``d``).
        """
        values = _planar(_robot_platform(path))
        values.update(overrides)
        return cls(**values)

    @property
    def m(self) -> float:
        return self.m_c + 2.0 * self.m_w

    @property
    def I_phi(self) -> float:
        return self.I_c + 0.5 * self.m_w * self.b_v ** 2


class Platform:
    """Unreduced and reduced (S(q)) dynamics of the differential-drive platform."""

    def __init__(self, params: PlatformParams | None = None):
        self.p = params or PlatformParams()

    # ---- unreduced model -------------------------------------------------
    def mass_matrix(self, q):
        p = self.p
        s, c = np.sin(q[2]), np.cos(q[2])
        md = p.m_c * p.d  # only the chassis COM is offset
        M = np.zeros((NQ, NQ))
        M[0, 0] = M[1, 1] = p.m
        M[0, 2] = M[2, 0] = -md * s
        M[1, 2] = M[2, 1] = md * c
        M[2, 2] = p.I_phi + p.m_c * p.d ** 2
        M[3, 3] = M[4, 4] = p.I_w
        return M

    def mass_matrix_derivative(self, q):
        """dM[i, j, k] = d M_ij / d q_k (only k = 2, phi, is non-zero)."""
        md = self.p.m_c * self.p.d
        s, c = np.sin(q[2]), np.cos(q[2])
        dM = np.zeros((NQ, NQ, NQ))
        dM[0, 2, 2] = dM[2, 0, 2] = -md * c
        dM[1, 2, 2] = dM[2, 1, 2] = -md * s
        return dM

    def coriolis_matrix(self, q, qdot):
        """Christoffel-symbol C(q, q'), so that M' - 2C is skew-symmetric."""
        dM = self.mass_matrix_derivative(q)
        # c_ijk = 1/2 (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i)
        gam = 0.5 * (dM + np.einsum("ikj->ijk", dM) - np.einsum("jki->ijk", dM))
        return gam @ np.asarray(qdot, float)

    def E(self, q=None):
        E = np.zeros((NQ, 2))
        E[3, 0] = E[4, 1] = 1.0
        return E

    def A(self, q):
        p = self.p
        s, c = np.sin(q[2]), np.cos(q[2])
        h = 0.5 * p.r_v
        return np.array([
            [-s, c, 0.0, 0.0, 0.0],                       # (3.2): no lateral slip
            [c, s, 0.0, -h, -h],                          # forward speed = r (th_r'+th_l')/2
            [0.0, 0.0, 1.0, -p.r_v / p.b_v, p.r_v / p.b_v],  # phi' = r (th_r'-th_l')/b
        ])

    def A_dot(self, q, qdot):
        s, c = np.sin(q[2]), np.cos(q[2])
        w = qdot[2]
        Ad = np.zeros((3, NQ))
        Ad[0, 0], Ad[0, 1] = -c * w, -s * w
        Ad[1, 0], Ad[1, 1] = -s * w, c * w
        return Ad

    # ---- reduction q' = S zeta (3.12), (3.28) -----------------------------
    def S(self, q):
        p = self.p
        s, c = np.sin(q[2]), np.cos(q[2])
        h = 0.5 * p.r_v
        k = p.r_v / p.b_v
        return np.array([
            [h * c, h * c],
            [h * s, h * s],
            [k, -k],
            [1.0, 0.0],
            [0.0, 1.0],
        ])

    def S_dot(self, q, zeta):
        p = self.p
        s, c = np.sin(q[2]), np.cos(q[2])
        h = 0.5 * p.r_v
        w = (p.r_v / p.b_v) * (zeta[0] - zeta[1])
        Sd = np.zeros((NQ, 2))
        Sd[0, :] = -h * s * w
        Sd[1, :] = h * c * w
        return Sd

    def reduced(self, q, zeta):
        """(M_bar, C_bar, E_bar) of (3.22): S^T M S, S^T M S' + S^T C S, S^T E."""
        S = self.S(q)
        M = self.mass_matrix(q)
        C = self.coriolis_matrix(q, S @ zeta)
        Mb = S.T @ M @ S
        Cb = S.T @ M @ self.S_dot(q, zeta) + S.T @ C @ S
        Eb = S.T @ self.E(q)
        return Mb, Cb, Eb

    def forward(self, q, zeta, tau):
        Mb, Cb, Eb = self.reduced(q, zeta)
        return np.linalg.solve(Mb, Eb @ tau - Cb @ zeta)

    def inverse(self, q, zeta, zeta_dot):
        Mb, Cb, Eb = self.reduced(q, zeta)
        return np.linalg.solve(Eb, Mb @ zeta_dot + Cb @ zeta)

    def constraint_force(self, q, zeta, tau):
        """lambda from the reduction: A^T lambda = E tau - C q' - M q'' (q'' = S zeta' + S' zeta).

        Solved by least squares (exact, since the residual lies in range(A^T)).
        lambda[0] is the lateral force of row (3.2); lambda[1:] belong to the
        rolling rows.
        """
        S = self.S(q)
        qd = S @ zeta
        qdd = S @ self.forward(q, zeta, tau) + self.S_dot(q, zeta) @ zeta
        r = self.E(q) @ tau - self.coriolis_matrix(q, qd) @ qd - self.mass_matrix(q) @ qdd
        A = self.A(q)
        return np.linalg.solve(A @ A.T, A @ r)

    def kkt_forward(self, q, qdot, tau):
        """Solve [M A^T; A 0][q''; lambda] = [E tau - C q'; -A' q'] -> (q'', lambda)."""
        M = self.mass_matrix(q)
        A = self.A(q)
        nc = A.shape[0]
        K = np.zeros((NQ + nc, NQ + nc))
        K[:NQ, :NQ] = M
        K[:NQ, NQ:] = A.T
        K[NQ:, :NQ] = A
        rhs = np.concatenate([self.E(q) @ tau - self.coriolis_matrix(q, qdot) @ qdot,
                              -self.A_dot(q, qdot) @ qdot])
        sol = np.linalg.solve(K, rhs)
        return sol[:NQ], sol[NQ:]

    def kinetic_energy(self, q, qdot):
        return 0.5 * qdot @ self.mass_matrix(q) @ qdot

    def rhs(self, t, state, tau_fn):
        """state = [q (5), zeta (2)]; tau_fn(t, q, zeta) -> wheel torques (2)."""
        q, zeta = state[:NQ], state[NQ:]
        tau = np.asarray(tau_fn(t, q, zeta), float)
        return np.concatenate([self.S(q) @ zeta, self.forward(q, zeta, tau)])
