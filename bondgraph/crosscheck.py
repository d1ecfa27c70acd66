"""Cross-check of a bond-graph MDH chain against the independent Lagrange reference.

Takes compiled bond-graph systems of a chain (torque-driven: inputs
``tau1..n``, outputs ``q1..n`` and ``w1..n``; optionally a flow-driven variant
whose joint velocities are sources in t) and the chain's parameter dict (the
``finger.json`` schema), and returns a :class:`CrosscheckReport` with the
figures of each experiment of thesis 3.1.5.2(b) / 3.2.7.1:

* pointwise forward dynamics, mass matrix and gravity torques at random states;
* open-loop tracking of q_d = [0.25 t^2, 0.2 t^2, 0.15 t^2, 0.1 t^2] under the
  reference's inverse-dynamics torques (a sampled torque table);
* closed-loop computed-torque control (3.106) with the reference as the
  controller's model and the bond-graph model as the plant;
* the flow-driven variant: joint efforts vs inverse-dynamics torques.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from .equations import EquationSystem
from .errors import SimulationError
from .simulate import InputTable, SimulationResult, SolverOptions, compile_backend, simulate

__all__ = ["CrosscheckReport", "ChainMap", "pointwise", "open_loop", "closed_loop", "flow_driven",
           "desired_trajectory", "crosscheck_chain"]

COEFFS = (0.25, 0.2, 0.15, 0.1)


def desired_trajectory(n: int, coeffs: Sequence[float] = COEFFS):
    """q_d = c t^2 (thesis experiment); returns functions of t for q, qd, qdd."""
    c = np.array(list(coeffs)[:n] + [0.1] * max(0, n - len(coeffs)))
    return (lambda t: c * t * t, lambda t: 2 * c * t, lambda t: 2 * c + 0 * t)


class ChainMap:
    """Where q_i and qd_i live in a compiled chain's state vector (found from its outputs)."""

    def __init__(self, system: EquationSystem, n: int, backend: str = "auto"):
        self.system = system
        self.n = n
        self.model = compile_backend(system, backend)
        names = system.state_names
        outs = system.output_names
        self.p = np.array([v for _, _, v, _ in system.parameters], dtype=float)
        self.nu = len(system.inputs)
        nx = len(names)
        zero_u = np.zeros(self.nu)
        y0 = self.model.outputs(0.0, np.zeros(nx), zero_u, self.p)
        self.q_idx, self.w_idx = [], []
        for i in range(n):
            for label, dest in ((f"q{i + 1}", self.q_idx), (f"w{i + 1}", self.w_idx)):
                if label not in outs:  # a located error listing every missing output
                    from .robot_crosscheck import chain_contract, check_contract
                    check_contract(system, inputs=(), outputs=chain_contract(n)[1], command="crosscheck",
                                   contract=f"a serial chain of {n} joints: outputs joint angles [rad], "
                                            f"rates [rad/s]")
                    raise SimulationError(f"the chain model has no output '{label}'")
                k_out = outs.index(label)
                hit = None
                for k in range(nx):
                    e = np.zeros(nx)
                    e[k] = 1.0
                    if abs(self.model.outputs(0.0, e, zero_u, self.p)[k_out] - y0[k_out] - 1.0) < 1e-12:
                        hit = k
                        break
                if hit is None:
                    raise SimulationError(f"output '{label}' is not a state of the chain model")
                dest.append(hit)
        self.tau_idx = [system.input_names.index(f"tau{i + 1}") for i in range(n)] \
            if all(f"tau{i + 1}" in system.input_names for i in range(n)) else None

    def state(self, q, qd) -> np.ndarray:
        x = np.zeros(len(self.system.state_names))
        x[self.q_idx] = q
        x[self.w_idx] = qd
        return x

    def qdd(self, q, qd, tau) -> np.ndarray:
        u = np.zeros(self.nu)
        u[self.tau_idx] = tau
        return self.model.derivatives(0.0, self.state(q, qd), u, self.p)[self.w_idx]


@dataclass
class CrosscheckReport:
    figures: dict = field(default_factory=dict)
    results: dict = field(default_factory=dict)

    def lines(self) -> list[str]:
        return [f"{k}: {v:.3e}" if isinstance(v, float) else f"{k}: {v}" for k, v in self.figures.items()]


def pointwise(system: EquationSystem, ref, n_points: int = 1000, seed: int = 0, backend: str = "auto",
              tau_scale: float | None = None) -> dict:
    """Max relative differences of qdd, M and G over random states."""
    n = ref.n
    cm = ChainMap(system, n, backend)
    rng = np.random.default_rng(seed)
    if tau_scale is None:
        tau_scale = float(np.max(np.abs(ref.gravity(np.full(n, 0.5))))) + 1e-3
    worst_qdd = worst_m = worst_g = 0.0
    from .simulate import mass_matrix

    for k in range(n_points):
        q = rng.uniform(-np.pi, np.pi, n)
        qd = rng.uniform(-2, 2, n)
        tau = rng.uniform(-tau_scale, tau_scale, n)
        a = cm.qdd(q, qd, tau)
        a_ref = ref.forward_dynamics(q, qd, tau)
        worst_qdd = max(worst_qdd, np.max(np.abs(a - a_ref)) / max(np.max(np.abs(a_ref)), 1e-300))
        if k < min(n_points, 200):
            u = np.zeros(cm.nu)
            M, f = mass_matrix(system, cm.state(q, np.zeros(n)), u, 0.0)
            Mq = M[np.ix_(cm.w_idx, cm.w_idx)]
            M_ref = ref.mass_matrix(q)
            worst_m = max(worst_m, np.max(np.abs(Mq - M_ref)) / np.max(np.abs(M_ref)))
            G_ref = ref.gravity(q)
            worst_g = max(worst_g, np.max(np.abs(-f[cm.w_idx] - G_ref)) / max(np.max(np.abs(G_ref)), 1e-300))
    return {"qdd_rel": worst_qdd, "mass_matrix_rel": worst_m, "gravity_rel": worst_g, "points": n_points}


def _q_of(res: SimulationResult, n: int) -> np.ndarray:
    return np.column_stack([res[f"q{i + 1}"] for i in range(n)])


def open_loop(system: EquationSystem, ref, stop: float = 0.2, table_dt: float = 1e-4,
              backend: str = "auto", options: SolverOptions | None = None) -> tuple[float, SimulationResult, np.ndarray]:
    """Drive the model with the reference's inverse-dynamics torques (a sampled table)."""
    n = ref.n
    qf, qdf, qddf = desired_trajectory(n)
    tt = np.arange(0.0, stop + table_dt / 2, table_dt)
    taus = np.array([ref.inverse_dynamics(qf(t), qdf(t), qddf(t)) for t in tt])
    inputs = {f"tau{i + 1}": (tt, taus[:, i]) for i in range(n)}
    opts = options or SolverOptions("DOP853", 1e-10, 1e-12, max_step=table_dt)
    res = simulate(system, stop, step=1e-3, inputs=inputs, options=opts, backend=backend)
    err = np.max(np.abs(_q_of(res, n) - np.array([qf(t) for t in res.time])))
    return float(err), res, taus


def closed_loop(system: EquationSystem, ref, stop: float = 2.0, kp: float = 400.0, kv: float = 40.0,
                backend: str = "auto", options: SolverOptions | None = None):
    """Computed-torque control (3.106): reference model in the controller, bond graph as the plant."""
    n = ref.n
    qf, qdf, qddf = desired_trajectory(n)
    q_names = [f"q{i + 1}" for i in range(n)]
    w_names = [f"w{i + 1}" for i in range(n)]
    tau_names = [f"tau{i + 1}" for i in range(n)]

    def controller(t, x, y):
        q = np.array([y[k] for k in q_names])
        qd = np.array([y[k] for k in w_names])
        tau = ref.computed_torque(q, qd, qf(t), qdf(t), qddf(t), kp, kv)
        return dict(zip(tau_names, tau))

    opts = options or SolverOptions("DOP853", 1e-12, 1e-14)
    res = simulate(system, stop, step=1e-2, controller=controller, options=opts, backend=backend)
    err = np.max(np.abs(_q_of(res, n) - np.array([qf(t) for t in res.time])))
    taus = np.array([ref.computed_torque(_q_of(res, n)[i], np.array([res[w][i] for w in w_names]),
                                         qf(t), qdf(t), qddf(t), kp, kv) for i, t in enumerate(res.time)])
    return float(err), res, taus


def flow_driven(system_flow: EquationSystem, ref, effort_names: Sequence[str], stop: float = 1.0,
                backend: str = "auto") -> tuple[float, SimulationResult]:
    """Joint efforts of the velocity-driven model vs the reference's inverse dynamics."""
    n = ref.n
    qf, qdf, qddf = desired_trajectory(n)
    record = [n for n in effort_names if n not in system_flow.output_names]
    res = simulate(system_flow, stop, step=stop / 50, record=record,
                   options=SolverOptions("DOP853", 1e-12, 1e-14), backend=backend)
    worst = 0.0
    for k, t in enumerate(res.time):
        tau_ref = ref.inverse_dynamics(qf(t), qdf(t), qddf(t))
        tau = np.array([res[nm][k] for nm in effort_names])
        worst = max(worst, np.max(np.abs(tau - tau_ref)) / np.max(np.abs(tau_ref)))
    return float(worst), res


def crosscheck_chain(system: EquationSystem, ref, *, system_flow: EquationSystem | None = None,
                     effort_names: Sequence[str] = (), n_points: int = 1000, backend: str = "auto",
                     progress: Callable[[str], None] | None = None, closed: bool = True) -> CrosscheckReport:
    """Run every experiment and collect the figures."""
    rep = CrosscheckReport()
    say = progress or (lambda s: None)
    say(f"pointwise forward dynamics at {n_points} random states")
    rep.figures.update({f"pointwise {k}": v for k, v in pointwise(system, ref, n_points, backend=backend).items()})
    say("open loop 0-0.2 s with a 0.1 ms torque table")
    err, res, taus = open_loop(system, ref, backend=backend)
    rep.figures["open-loop max |q - q_d| [rad]"] = err
    rep.results["open_loop"] = (res, taus, np.arange(len(taus)) * 1e-4)
    if closed:
        say("closed loop 0-2 s, computed torque kp=400 kv=40")
        err, res, taus = closed_loop(system, ref, backend=backend)
        rep.figures["closed-loop max |q - q_d| [rad]"] = err
        rep.results["closed_loop"] = (res, taus, res.time)
    if system_flow is not None:
        say("flow-driven variant: joint efforts vs inverse dynamics")
        err, res = flow_driven(system_flow, ref, effort_names, backend=backend)
        rep.figures["flow-driven max rel |tau - tau_ref|"] = err
        rep.results["flow_driven"] = res
    return rep
