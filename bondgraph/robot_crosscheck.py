"""Cross-check of the bond-graph robots against the Lagrange reference (thesis 3.2.7.2, Fig 3.41).

In
    A compiled robot (:class:`~bondgraph.equations.EquationSystem` of one of
    the ``robots/*.bg`` files, names of the robot contract: inputs
    ``tau_<j>``, ``tau_wheel_r/l``; outputs ``q_<j>``, ``w_<j>``, ``x_c``,
    ``y_c``, ``phi``, ``theta_r/l``, ``omega_r/l``) and its reference model
    (``bondgraph.reference.mobile.MobileManipulator`` or, for the fixed-base
    upper body, :class:`FixedBaseReference` around the tree
    :class:`~bondgraph.reference.lagrange.LagrangeModel`).
Out
    :class:`RobotCrosscheckReport`: the figures of each experiment and the
    runs behind them (for :func:`plot_fig341` and the CLI's ``--plot``).

The experiment of thesis 3.2.7.2 (:class:`Fig341Trajectory`)::

    v_d = 0.1 t,  omega_d = 0.05 t                      (platform, 3.28 inverted)
    q_w1d = 0.1 t^2, q_w2d = 0.2 t^2,
    q_r1d .. q_r7d = 0.3 t^2 .. 0.9 t^2,  q_l1d .. q_l7d = -0.3 t^2 .. -0.9 t^2
    fingers (the 50-DOF robot): [0.25, 0.2, 0.15, 0.1] t^2 per finger (3.1.5.2(b))

Experiments:

* :func:`pointwise` -- reduced accelerations ``zeta'`` of the bond-graph model
  against ``forward_dynamics`` of the reference at random states and torques;
  the mass matrix of the implicit form against ``M_bar`` when the velocity
  states are the reduced velocities themselves;
* :func:`path_stability` -- the largest real eigenvalue of the linearised
  open-loop dynamics along the desired path, and the growth ``||Phi(t)||`` of
  the state-transition matrix (how fast an open-loop error must grow);
* :func:`open_loop` -- the reference's inverse-dynamics torques along the path
  (a Chebyshev interpolant of them, checked against direct evaluations)
  driving the bond-graph robot over a horizon set by :func:`path_stability`;
* :func:`closed_loop` -- computed torque (3.106) with the reference as the
  controller's model and the bond-graph robot as the plant.

Reduced coordinates ``r``: the coordinates whose rates are ``zeta`` (the wheel
angles and the joint angles); the platform pose ``x_c, y_c, phi`` follows from
``q' = S(q) zeta``.  The tracking error is ``max |q - q_d|`` over every
generalised coordinate, the pose included.
"""
from __future__ import annotations

import json
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .equations import EquationSystem
from .errors import SimulationError
from .simulate import SimulationResult, SolverOptions, compile_backend, simulate

__all__ = [
    "ROBOTS",
    "RobotSpec",
    "FixedBaseReference",
    "Fig341Trajectory",
    "RobotMap",
    "TorquePath",
    "RobotCrosscheckReport",
    "load_reference",
    "pointwise",
    "path_stability",
    "open_loop",
    "closed_loop",
    "crosscheck_robot",
    "output_name",
    "velocity_output_name",
    "joint_coefficient",
    "check_contract",
    "chain_contract",
    "robot_contract",
]

#: coefficients c of q_d = c t^2 (thesis 3.2.7.2) by joint name without the ``q_`` prefix
UPPER_BODY_COEFFS = {"w1": 0.1, "w2": 0.2, **{f"r{k}": 0.2 + 0.1 * k for k in range(1, 8)},
                     **{f"l{k}": -(0.2 + 0.1 * k) for k in range(1, 8)}}
#: finger trajectory of thesis 3.1.5.2(b): [0.25, 0.2, 0.15, 0.1] t^2 for joints 1..4
FINGER_COEFFS = (0.25, 0.2, 0.15, 0.1)
#: platform reference velocities v_d = V_RATE t [m/s], omega_d = OMEGA_RATE t [rad/s]
V_RATE, OMEGA_RATE = 0.1, 0.05
POSE = ("x_c", "y_c", "phi")
#: outputs of joints coupled to a reference coordinate: the little finger follows the ring finger
COUPLED = re.compile(r"q_([rl]h)_l([1-4])")


def joint_coefficient(name: str) -> float:
    """c of ``q_d = c t^2`` for a joint (``q_w1``, ``q_r3``, ``q_rh_i2`` ...); 0 for the head."""
    j = name[2:] if name.startswith("q_") else name
    if j in UPPER_BODY_COEFFS:
        return UPPER_BODY_COEFFS[j]
    m = re.fullmatch(r"[rl]h_[a-z]([1-4])", j)
    if m:
        return FINGER_COEFFS[int(m.group(1)) - 1]
    return 0.0  # neck and eyes: not moved in the experiment (3.2.7.2 neglects them)


def output_name(coordinate: str) -> str:
    """The robot output that carries a generalised coordinate (contract names: the same)."""
    return coordinate


def velocity_output_name(coordinate: str) -> str:
    """The robot output that carries the rate of a reduced coordinate: theta_r -> omega_r, q_j -> w_j."""
    if coordinate.startswith("theta_"):
        return "omega_" + coordinate[len("theta_"):]
    if coordinate.startswith("q_"):
        return "w_" + coordinate[2:]
    raise SimulationError(f"no velocity output for the coordinate '{coordinate}'")


# ------------------------------------------------------------------ contract
def _unit_of(name: str) -> str:
    """The unit a contract signal carries (for messages)."""
    if name.startswith("tau"):
        return "N*m"
    if name in ("x_c", "y_c"):
        return "m"
    if name.startswith(("w", "omega_")):
        return "rad/s"
    return "rad"


def _ranges(names: Sequence[str]) -> str:
    """``q1..q4`` for a run of names that differ only in a trailing number, else a list."""
    groups: list[list] = []
    for n in names:
        m = re.fullmatch(r"(.*?)(\d+)", n)
        if groups and m and groups[-1][0] == m.group(1) and groups[-1][2] + 1 == int(m.group(2)):
            groups[-1][2] += 1
            continue
        groups.append([m.group(1), int(m.group(2)), int(m.group(2))] if m else [n, None, None])
    out = []
    for stem, lo, hi in groups:
        if lo is None:
            out.append(stem)
        elif lo == hi:
            out.append(f"{stem}{lo}")
        else:
            out.append(f"{stem}{lo}..{stem}{hi}")
    return ", ".join(out)


def _short_list(names: Sequence[str], limit: int = 16) -> str:
    if not names:
        return "none"
    more = f", ... (+{len(names) - limit} more)" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


def _part_output(missing: str, outputs: Sequence[str]) -> str | None:
    """An output of a part that could carry ``missing`` (``q1`` -> ``finger.q[1]``), or None."""
    m = re.fullmatch(r"(.*?)_?(\d+)", missing)
    tails = {"." + missing}
    if m:
        tails |= {f".{m.group(1)}[{m.group(2)}]", f".{m.group(1)}{m.group(2)}"}
    hits = [o for o in outputs if "." in o and any(o.endswith(t) for t in tails)]
    return min(hits, key=lambda o: (o.count("."), len(o))) if hits else None


def check_contract(model, *, inputs: Sequence[str], outputs: Sequence[str], command: str,
                   contract: str) -> None:
    """Raise one located :class:`SimulationError` listing every contract signal the model lacks.

    ``model`` is a :class:`~bondgraph.model.Model` or a compiled
    :class:`~bondgraph.equations.EquationSystem` (its ``model`` gives the
    place).  Each missing input or output is an error at the model's
    declaration (``file:line:col``), with a did-you-mean among the model's own
    signals or a part's output to export; a note says what the command
    expects (``contract``) and which inputs and outputs the model has.
    """
    import dataclasses
    import difflib

    from .errors import Diagnostic

    src = getattr(model, "model", None) if isinstance(model, EquationSystem) else model
    if isinstance(model, EquationSystem):
        have_in, have_out = list(model.input_names), list(model.output_names)
    else:
        have_in, have_out = list(model.inputs), list(model.outputs)
    name = getattr(model, "name", "model")
    span = getattr(src, "span", None)
    quiet = dataclasses.replace(span, text="") if span is not None else None  # quote the line once
    own_out = [o for o in have_out if "." not in o]
    diags = []
    for kind, want, have, own in (("input", inputs, have_in, have_in),
                                  ("output", outputs, have_out, own_out)):
        missing = [n for n in want if n not in have]
        if not missing:
            continue
        if len(missing) > 4:
            listed = _ranges(missing)
        else:
            items = []
            for n in missing:
                close = difflib.get_close_matches(n, [o for o in own if o not in want], n=1, cutoff=0.6)
                part = _part_output(n, have) if kind == "output" else None
                if close:
                    items.append(f"'{n}' (did you mean '{close[0]}'?)")
                elif part:
                    items.append(f"'{n}' (add `output {n} [{_unit_of(n)}] = {part}`)")
                else:
                    items.append(f"'{n}'")
            listed = ", ".join(items)
        plural = "s" if len(missing) > 1 else ""
        diags.append(Diagnostic(f"model '{name}' has no {kind}{plural} {listed}, which `{command}` needs",
                                quiet if diags else span, "error", name))
    if not diags:
        return
    diags.append(Diagnostic(f"`{command}` expects {contract}: inputs {_ranges(inputs)}; outputs "
                            f"{_ranges(outputs)}. The model has inputs {_short_list(have_in)}; "
                            f"outputs {_short_list(own_out)}", quiet, "note", name))
    raise SimulationError(diagnostics=diags)


def chain_contract(n: int) -> tuple[list[str], list[str]]:
    """(inputs, outputs) of a torque-driven chain for :mod:`bondgraph.crosscheck`: tau_i; q_i, w_i."""
    return ([f"tau{i + 1}" for i in range(n)],
            [f"q{i + 1}" for i in range(n)] + [f"w{i + 1}" for i in range(n)])


def robot_contract(ref) -> tuple[list[str], list[str]]:
    """(inputs, outputs) a robot needs for its reference: the torques; coordinates and rates."""
    velocities = list(getattr(ref, "velocity_names", None)
                      or [velocity_output_name(n) for n in ref.coordinate_names if n not in POSE])
    return list(ref.input_names), [output_name(n) for n in ref.coordinate_names] + velocities


# ------------------------------------------------------------------ references
class FixedBaseReference:
    """The fixed-base upper body through the reference API of ``MobileManipulator``.

    Wraps a tree :class:`~bondgraph.reference.lagrange.LagrangeModel`
    (``M qdd + C qd + G = tau``): ``zeta = qd``, ``S = I``, ``E_bar = I``.
    """

    def __init__(self, model):
        self.model = model
        self.coordinate_names = list(model.joint_names)
        self.velocity_names = [velocity_output_name(n) for n in model.joint_names]
        self.input_names = ["tau_" + n[2:] if n.startswith("q_") else "tau_" + n for n in model.joint_names]
        self.n = model.n

    @classmethod
    def upper_body(cls, path: str | Path | None = None) -> FixedBaseReference:
        from .reference.lagrange import LagrangeModel
        from .resources import library_dir

        path = Path(path) if path is not None else library_dir() / "data" / "robot.json"
        return cls(LagrangeModel.from_dict(json.loads(path.read_text())["upper_body"]))

    def qdot(self, q, zeta):
        return np.asarray(zeta, dtype=float)

    def S(self, q):
        return np.eye(self.n)

    def reduced_mass_matrix(self, q):
        return self.model.mass_matrix(q)

    def reduced_bias(self, q, zeta):
        return self.model.coriolis(q, zeta) + self.model.gravity(q)

    def forward_dynamics(self, q, zeta, tau):
        return self.model.forward_dynamics(q, zeta, tau)

    def inverse_dynamics(self, q, zeta, zeta_dot):
        return self.model.inverse_dynamics(q, zeta, zeta_dot)

    def total_energy(self, q, zeta):
        return self.model.total_energy(q, zeta)


@dataclass(frozen=True)
class RobotSpec:
    """A robot of the contract: its ``.bg`` file (in ``robots/``) and its reference options."""

    file: str
    platform: bool
    hands: bool = False
    head: bool = False
    dof: int = 0


#: the robots ``bondgraph crosscheck --robot NAME`` knows (the finger is handled by :mod:`.crosscheck`)
ROBOTS = {
    "upper_body": RobotSpec("upper_body.bg", platform=False, dof=16),
    "mobile_manipulator": RobotSpec("mobile_manipulator.bg", platform=True, dof=18),
    "mobile_manipulator_hands": RobotSpec("mobile_manipulator_hands.bg", platform=True, hands=True, dof=50),
    "assistant": RobotSpec("assistant.bg", platform=True, hands=True, head=True, dof=56),
}


def load_reference(spec: RobotSpec, path: str | Path | None = None):
    """The reference model of a robot: ``MobileManipulator.from_robot(path, platform=, hands=, head=)``.

    The fixed-base upper body falls back to :class:`FixedBaseReference` when
    ``bondgraph.reference.mobile`` is not available.
    """
    try:
        from .reference.mobile import MobileManipulator
    except ImportError:
        if spec.platform or spec.hands or spec.head:
            raise SimulationError("the mobile-manipulator reference (bondgraph.reference.mobile) "
                                  "is not available") from None
        return FixedBaseReference.upper_body(path)
    return MobileManipulator.from_robot(path, platform=spec.platform, hands=spec.hands, head=spec.head)


def _platform_params(ref) -> tuple[float, float] | None:
    """(r_v, b_v) read off S(q) at phi = 0 (rows x', phi' of (3.28)); None without a platform."""
    names = list(ref.coordinate_names)
    if "phi" not in names:
        return None
    S = np.asarray(ref.S(np.zeros(len(names))), dtype=float)
    ix, ip = names.index("x_c"), names.index("phi")
    half_r, r_over_b = S[ix, 0], S[ip, 0]
    return 2 * half_r, 2 * half_r / r_over_b


# ------------------------------------------------------------------ trajectory
class Fig341Trajectory:
    """The desired motion of thesis 3.2.7.2 in the reference's coordinates.

    Platform: ``v_d = a t``, ``omega_d = b t`` (a = 0.1, b = 0.05); the wheel
    rates invert (3.28), ``theta_r' = (v + b_v omega / 2) / r_v`` and
    ``theta_l' = (v - b_v omega / 2) / r_v``; the pose is the exact integral of
    ``q' = S(q) zeta_d``: ``phi = b t^2 / 2``, ``x_c = (a / b) sin phi``,
    ``y_c = (a / b)(1 - cos phi)`` (a circle of radius a / b = 2 m).
    Joints: ``q_d = c t^2`` with c from :func:`joint_coefficient`.
    """

    def __init__(self, ref, v_rate: float = V_RATE, omega_rate: float = OMEGA_RATE,
                 coefficients: dict | None = None):
        self.ref = ref
        self.coordinate_names = list(ref.coordinate_names)
        self.platform = "phi" in self.coordinate_names
        self.reduced_names = [n for n in self.coordinate_names if n not in POSE]
        coefficients = coefficients or {}
        self.a, self.b = v_rate, omega_rate
        c = []
        for n in self.reduced_names:
            if n.startswith("theta_"):
                c.append(0.0)  # filled in below
            else:
                c.append(coefficients.get(n, joint_coefficient(n)))
        self.c = np.array(c)  # r_d = c t^2 for the joints, zeta_d = 2 c t
        if self.platform:
            r_v, b_v = _platform_params(ref)
            self.r_v, self.b_v = r_v, b_v
            for side, sign in (("theta_r", 1.0), ("theta_l", -1.0)):
                # theta' = (a t +- b_v b t / 2) / r_v = 2 c t
                self.c[self.reduced_names.index(side)] = 0.5 * (self.a + sign * b_v * self.b / 2) / r_v
        self._red_idx = [self.coordinate_names.index(n) for n in self.reduced_names]

    def pose(self, t: float) -> np.ndarray:
        phi = 0.5 * self.b * t * t
        if self.b == 0.0:
            return np.array([0.5 * self.a * t * t, 0.0, 0.0])
        rad = self.a / self.b
        return np.array([rad * np.sin(phi), rad * (1.0 - np.cos(phi)), phi])

    def reduced(self, t: float) -> np.ndarray:
        """r_d(t): wheel and joint angles."""
        return self.c * t * t

    def q(self, t: float) -> np.ndarray:
        """q_d(t) in the reference's generalised coordinates."""
        q = np.zeros(len(self.coordinate_names))
        q[self._red_idx] = self.reduced(t)
        if self.platform:
            q[[self.coordinate_names.index(n) for n in POSE]] = self.pose(t)
        return q

    def zeta(self, t: float) -> np.ndarray:
        return 2.0 * self.c * t

    def zeta_dot(self, t: float) -> np.ndarray:
        return 2.0 * self.c + 0.0 * t

    def reduced_of(self, q: np.ndarray) -> np.ndarray:
        return np.asarray(q)[..., self._red_idx]

    def torque(self, t: float) -> np.ndarray:
        """The reference's inverse-dynamics torques along the path."""
        return np.asarray(self.ref.inverse_dynamics(self.q(t), self.zeta(t), self.zeta_dot(t)), dtype=float)


class TorquePath:
    """The inverse-dynamics torques along the path as a Chebyshev interpolant on [0, T].

    The torques are analytic in t, so the interpolant converges geometrically;
    the degree is raised until the values at the midpoints between nodes (not
    used for the fit) agree with direct evaluations to ``tol`` relative.
    ``max_rel_error`` holds that check.  One evaluation per time serves every
    input (:meth:`input_functions`).
    """

    def __init__(self, traj: Fig341Trajectory, stop: float, tol: float = 1e-12, degree: int = 32,
                 max_degree: int = 1024):
        from numpy.polynomial import chebyshev as C

        self.stop = float(stop)
        self.evaluations = 0
        cache: dict[float, np.ndarray] = {}

        def f(t):
            if t not in cache:
                cache[t] = traj.torque(t)
                self.evaluations += 1
            return cache[t]

        while True:
            # Chebyshev points of the second kind (extrema) map onto [0, T]
            x = np.cos(np.pi * np.arange(degree + 1) / degree)[::-1]
            tt = 0.5 * self.stop * (x + 1.0)
            vals = np.array([f(float(t)) for t in tt])
            self.coef = C.chebfit(x, vals, degree)
            xm = np.cos(np.pi * (np.arange(degree) + 0.5) / degree)[::-1]
            tm = 0.5 * self.stop * (xm + 1.0)
            exact = np.array([f(float(t)) for t in tm])
            approx = C.chebval(xm, self.coef).T
            scale = max(float(np.max(np.abs(vals))), 1e-300)
            self.max_rel_error = float(np.max(np.abs(approx - exact)) / scale)
            self.degree = degree
            if self.max_rel_error <= tol or 2 * degree > max_degree:
                break
            degree *= 2
        self._C = C
        self._last = (None, None)

    def __call__(self, t: float) -> np.ndarray:
        if self._last[0] != t:
            x = 2.0 * t / self.stop - 1.0
            self._last = (t, self._C.chebval(x, self.coef))
        return self._last[1]

    def input_functions(self, names: Sequence[str]) -> dict:
        """One smooth input callable per name (``breakpoints = ()``: no restarts, no probing)."""
        return {n: _Component(self, k) for k, n in enumerate(names)}


class _Component:
    """Input k of a :class:`TorquePath`; smooth, so it declares no breakpoints."""

    breakpoints = ()

    def __init__(self, path: TorquePath, k: int):
        self.path, self.k = path, k

    def __call__(self, t: float) -> float:
        return float(self.path(t)[self.k])


# ------------------------------------------------------------------ state maps
class RobotMap:
    """Where the reference's (q, zeta) live in a compiled robot's state vector.

    Each coordinate and each reduced velocity is found through its output
    (:func:`output_name`, the reference's ``velocity_names``): the one state
    whose perturbation moves that output linearly, ``y = s x_k`` (s = 1 for
    angles and rates, 1/I_w for a wheel momentum).  States not found that way
    are solved for by Newton's method on the outputs.  The map is checked at a
    random state: the outputs of ``state(q, zeta)`` read back (q, zeta).
    """

    def __init__(self, system: EquationSystem, ref, backend: str = "auto"):
        self.system = system
        self.ref = ref
        want_in, want_out = robot_contract(ref)  # before the (C) build
        check_contract(system, inputs=want_in, outputs=want_out, command="crosscheck --robot",
                       contract="the names of the robot contract (robots/*.bg) for its reference")
        self.model = compile_backend(system, backend)
        pv = system.parameter_values()
        self.p = np.array([pv[n] for n in system.parameter_names], dtype=float)
        self.nx = len(system.state_names)
        self.nu = len(system.input_names)
        self.coordinate_names = list(ref.coordinate_names)
        self.reduced_names = [n for n in self.coordinate_names if n not in POSE]
        outs = system.output_names
        self.q_out = [self._output(output_name(n)) for n in self.coordinate_names]
        #: the outputs of zeta: the reference's velocity names (omega_r, omega_l, w_w1 ...)
        self.velocity_names = list(getattr(ref, "velocity_names", None)
                                   or [velocity_output_name(n) for n in self.reduced_names])
        self.v_out = [self._output(n) for n in self.velocity_names]
        missing = [n for n in ref.input_names if n not in system.input_names]
        if missing:
            raise SimulationError(f"the robot model has no input(s) {', '.join(missing)}")
        self.tau_idx = [system.input_names.index(n) for n in ref.input_names]
        self._u0 = np.zeros(self.nu)
        # outputs at 0, e_k and 2 e_k for every state k: a coordinate or velocity output that is
        # s * x_k (linear in that one state) maps onto x_k with the scale s
        y0 = self._y(np.zeros(self.nx))
        y1 = np.array([self._y(e) for e in np.eye(self.nx)]) - y0
        y2 = np.array([self._y(2 * e) for e in np.eye(self.nx)]) - y0
        self.q_idx, self.q_scale = zip(*[self._state_of(k, y0, y1, y2) for k in self.q_out])
        self.v_idx, self.v_scale = zip(*[self._state_of(k, y0, y1, y2) for k in self.v_out])
        self.q_idx, self.v_idx = list(self.q_idx), list(self.v_idx)
        self.q_scale, self.v_scale = np.array(self.q_scale), np.array(self.v_scale)
        known = {i for i in self.q_idx + self.v_idx if i is not None}
        # coupled joints: a state that is an output named like q_rh_l3 (little finger) copies the
        # reference coordinate q_rh_r3 (ring finger), as in the reference (thesis 2.2.2.1)
        self.coupled = []
        for k_out, name in enumerate(outs):
            src = COUPLED.fullmatch(name)
            if src is None:
                continue
            master = f"q_{src.group(1)}_r{src.group(2)}"
            i, sc = self._state_of(k_out, y0, y1, y2)
            if i is not None and i not in known and master in self.coordinate_names:
                self.coupled.append((i, sc, self.coordinate_names.index(master)))
                known.add(i)
        self.free = [i for i in range(self.nx) if i not in known]
        self.unmatched = [k for k, i in zip(self.q_out + self.v_out, self.q_idx + self.v_idx) if i is None]
        if len(self.free) != len(self.unmatched):
            names = [outs[k] for k in self.unmatched]
            raise SimulationError(f"cannot map the reference state onto the model: {len(self.free)} states "
                                  f"are not outputs, but {len(self.unmatched)} outputs ({', '.join(names)}) "
                                  f"are not states")
        self.direct_velocities = all(i is not None for i in self.v_idx)
        #: the velocity states are the reduced velocities themselves (scale 1)
        self.velocity_states = self.direct_velocities and bool(np.all(self.v_scale == 1.0))
        rng = np.random.default_rng(12345)
        q, zeta = rng.uniform(-1, 1, len(self.q_out)), rng.uniform(-1, 1, len(self.v_out))
        back = np.concatenate(self.read(self._y(self.state(q, zeta))))
        if np.max(np.abs(back - np.concatenate((q, zeta)))) > 1e-10:
            raise SimulationError("cannot map the reference state onto the model: its outputs do not "
                                  "read back the coordinates and velocities that were set")

    def _output(self, name: str) -> int:
        if name not in self.system.output_names:
            raise SimulationError(f"the robot model has no output '{name}'")
        return self.system.output_names.index(name)

    def _y(self, x, u=None) -> np.ndarray:
        return np.asarray(self.model.outputs(0.0, x, self._u0 if u is None else u, self.p))

    def _state_of(self, k_out: int, y0, y1, y2):
        """(k, s) if output k_out = s * x_k + const, linear in x_k alone; (None, None) otherwise."""
        col1, col2 = y1[:, k_out], y2[:, k_out]
        moved = np.flatnonzero(np.abs(col1) > 1e-14)
        if len(moved) != 1:
            return None, None
        k = int(moved[0])
        s = float(col1[k])
        if abs(col2[k] - 2 * s) > 1e-12 * abs(s):
            return None, None
        return k, s

    def state(self, q, zeta) -> np.ndarray:
        x = np.zeros(self.nx)
        for i, s, v in zip(self.q_idx, self.q_scale, q):
            if i is not None:
                x[i] = v / s
        for i, s, v in zip(self.v_idx, self.v_scale, zeta):
            if i is not None:
                x[i] = v / s
        for i, s, j in self.coupled:
            x[i] = q[j] / s
        if self.free:
            target = np.concatenate((np.asarray(q, float), np.asarray(zeta, float)))
            want = np.array([target[j] for j, i in enumerate(self.q_idx + self.v_idx) if i is None])
            for _ in range(20):
                r = self._y(x)[self.unmatched] - want
                if np.max(np.abs(r)) <= 1e-14 * max(1.0, float(np.max(np.abs(want)))):
                    break
                J = np.zeros((len(self.free), len(self.free)))
                for c, i in enumerate(self.free):
                    h = 1e-6 * max(1.0, abs(x[i]))
                    xp, xm = x.copy(), x.copy()
                    xp[i] += h
                    xm[i] -= h
                    J[:, c] = (self._y(xp)[self.unmatched] - self._y(xm)[self.unmatched]) / (2 * h)
                x[self.free] -= np.linalg.solve(J, r)
        return x

    def read(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(q, zeta) from an output vector."""
        y = np.asarray(y)
        return y[self.q_out], y[self.v_out]

    def inputs(self, tau) -> np.ndarray:
        u = np.zeros(self.nu)
        u[self.tau_idx] = tau
        return u

    def zeta_dot(self, q, zeta, tau) -> np.ndarray:
        """The model's reduced accelerations at (q, zeta) under tau."""
        x = self.state(q, zeta)
        u = self.inputs(tau)
        dx = np.asarray(self.model.derivatives(0.0, x, u, self.p))
        if self.direct_velocities:
            return dx[self.v_idx] * self.v_scale
        h = 1e-7 / max(float(np.max(np.abs(dx))), 1e-300)
        return (self._y(x + h * dx, u)[self.v_out] - self._y(x - h * dx, u)[self.v_out]) / (2 * h)

    def velocity_block(self, q) -> np.ndarray:
        """The model's reduced mass matrix at q (zeta = 0).

        When the velocity states are the reduced velocities themselves it is
        their block of the implicit form ``M(x) der(x) = f``; otherwise (e.g.
        wheel momenta as states) it is the inverse of the exact response of
        zeta' to unit torques (zeta' is affine in tau, ``E_bar = I``).
        """
        nz = len(self.reduced_names)
        if self.velocity_states:
            from .simulate import mass_matrix

            M, _f = mass_matrix(self.system, self.state(q, np.zeros(nz)), self._u0, 0.0)
            return M[np.ix_(self.v_idx, self.v_idx)]
        zero = np.zeros(nz)
        a0 = self.zeta_dot(q, zero, zero)
        Minv = np.column_stack([self.zeta_dot(q, zero, e) - a0 for e in np.eye(nz)])
        return np.linalg.inv(Minv)


# ------------------------------------------------------------------ experiments
@dataclass
class RobotCrosscheckReport:
    figures: dict = field(default_factory=dict)
    results: dict = field(default_factory=dict)

    def lines(self) -> list[str]:
        return [f"{k}: {v:.3e}" if isinstance(v, float) else f"{k}: {v}" for k, v in self.figures.items()]


def pointwise(rmap: RobotMap, n_points: int = 1000, seed: int = 0, tau_scale: float = 20.0,
              n_mass: int = 50) -> dict:
    """Max relative differences of zeta' and M_bar between model and reference at random states.

    q: joint angles uniform in [-pi, pi], pose and wheel angles uniform in
    [-pi, pi] too; zeta uniform in [-2, 2]; tau uniform in [-tau_scale, tau_scale].
    """
    ref = rmap.ref
    rng = np.random.default_rng(seed)
    nq, nz = len(rmap.coordinate_names), len(rmap.reduced_names)
    worst_a = worst_m = 0.0
    for k in range(n_points):
        q = rng.uniform(-np.pi, np.pi, nq)
        zeta = rng.uniform(-2, 2, nz)
        tau = rng.uniform(-tau_scale, tau_scale, nz)
        a = rmap.zeta_dot(q, zeta, tau)
        a_ref = np.asarray(ref.forward_dynamics(q, zeta, tau))
        worst_a = max(worst_a, float(np.max(np.abs(a - a_ref)) / max(np.max(np.abs(a_ref)), 1e-300)))
        if k < n_mass:
            M = rmap.velocity_block(q)
            M_ref = np.asarray(ref.reduced_mass_matrix(q))
            worst_m = max(worst_m, float(np.max(np.abs(M - M_ref)) / np.max(np.abs(M_ref))))
    return {"zeta_dot_rel": worst_a, "mass_matrix_rel": worst_m, "points": n_points,
            "mass_points": min(n_points, n_mass),
            "mass_matrix_from": "implicit form" if rmap.velocity_states else "torque response"}


def _linearisation(rmap: RobotMap, x, u, eps: float = 1e-6) -> np.ndarray:
    """A = d der(x) / dx of the bond-graph robot at (x, u), central differences."""
    f = rmap.model.derivatives
    A = np.zeros((rmap.nx, rmap.nx))
    for k in range(rmap.nx):
        h = eps * max(1.0, abs(x[k]))
        xp, xm = x.copy(), x.copy()
        xp[k] += h
        xm[k] -= h
        A[:, k] = (np.asarray(f(0.0, xp, u, rmap.p)) - np.asarray(f(0.0, xm, u, rmap.p))) / (2 * h)
    return A


def path_stability(rmap: RobotMap, traj: Fig341Trajectory, stop: float, n_times: int = 101,
                   torques: Callable[[float], np.ndarray] | None = None) -> dict:
    """How unstable the open-loop path is.

    * ``max_real_eigenvalue``: the largest real part of the eigenvalues of the
      linearised dynamics ``A(t) = d der(x)/dx`` at (q_d(t), zeta_d(t), tau_d(t)),
      over ``n_times`` times in [0, stop] (frozen-time, as for the finger at q = 0);
    * ``growth``: ``||Phi(t)||_2`` of the state-transition matrix of
      ``dPhi/dt = A(t) Phi`` along the path (integrated with the same samples of
      A, linearly interpolated): how much an error made at t = 0 has grown by t.
    """
    from scipy.integrate import solve_ivp

    torques = torques or traj.torque
    ts = np.linspace(0.0, stop, n_times)
    As, eig = [], []
    for t in ts:
        x = rmap.state(traj.q(t), traj.zeta(t))
        A = _linearisation(rmap, x, rmap.inputs(torques(float(t))))
        As.append(A)
        eig.append(float(np.max(np.linalg.eigvals(A).real)))
    As = np.array(As)
    n = rmap.nx

    def rhs(t, y):
        s = min(max(t / stop * (n_times - 1), 0.0), n_times - 1 - 1e-12)
        i = int(s)
        w = s - i
        A = (1 - w) * As[i] + w * As[min(i + 1, n_times - 1)]
        return (A @ y.reshape(n, n)).ravel()

    sol = solve_ivp(rhs, (0.0, stop), np.eye(n).ravel(), t_eval=ts, rtol=1e-8, atol=1e-10)
    growth = np.array([np.linalg.norm(sol.y[:, k].reshape(n, n), 2) for k in range(sol.y.shape[1])])
    k = int(np.argmax(eig))
    return {"times": ts, "eigenvalue": np.array(eig), "max_real_eigenvalue": float(eig[k]),
            "at": float(ts[k]), "growth": growth}


def _coordinates(res: SimulationResult, rmap: RobotMap) -> np.ndarray:
    return np.column_stack([res[output_name(n)] for n in rmap.coordinate_names])


def _velocities(res: SimulationResult, rmap: RobotMap) -> np.ndarray:
    return np.column_stack([res[n] for n in rmap.velocity_names])


def open_loop(rmap: RobotMap, traj: Fig341Trajectory, stop: float, *, step: float | None = None,
              options: SolverOptions | None = None, backend: str = "auto",
              torques: TorquePath | None = None) -> dict:
    """The reference's inverse-dynamics torques (a checked Chebyshev interpolant) drive the model."""
    torques = torques or TorquePath(traj, stop)
    opts = options or SolverOptions("DOP853", 1e-12, 1e-14)
    t0 = time.perf_counter()
    res = simulate(rmap.system, stop, step=step or stop / 200,
                   inputs=torques.input_functions(rmap.ref.input_names), options=opts, backend=backend)
    wall = time.perf_counter() - t0
    q_d = np.array([traj.q(t) for t in res.time])
    err = np.abs(_coordinates(res, rmap) - q_d)
    return {"error": float(np.max(err)), "error_t": np.max(err, axis=1), "result": res, "q_d": q_d,
            "tau": np.array([torques(t) for t in res.time]), "torque_fit_rel": torques.max_rel_error,
            "wall": wall}


def closed_loop(rmap: RobotMap, traj: Fig341Trajectory, stop: float = 10.0, *, kp: float = 400.0,
                kv: float = 40.0, step: float | None = None, options: SolverOptions | None = None,
                backend: str = "auto") -> dict:
    """Computed torque (3.106): ``M_bar (zeta_d' + kv e' + kp e) + C_bar zeta + F_bar = E_bar tau``.

    The controller is the reference's ``computed_torque`` (its inverse
    dynamics at the measured (q, zeta) with the commanded acceleration); e =
    r_d - r (wheel and joint angles), e' = zeta_d - zeta.  The bond-graph
    robot is the plant.  The default solver is LSODA (Adams, about one
    controller call per step: 1530 calls for the 18-DOF robot over 10 s,
    against about 50 000 with DOP853 at the same tolerance).
    """
    ref = rmap.ref
    names = ref.input_names
    q_out, v_out = [rmap.system.output_names[k] for k in rmap.q_out], \
        [rmap.system.output_names[k] for k in rmap.v_out]
    calls = [0]

    own = getattr(ref, "computed_torque", None)

    def law(t, q, zeta):
        if own is not None:  # the reference's (3.106), e against its reduced positions
            return np.asarray(own(q, zeta, traj.reduced(t), traj.zeta(t), traj.zeta_dot(t), kp, kv), dtype=float)
        e = traj.reduced(t) - traj.reduced_of(q)
        e_dot = traj.zeta(t) - zeta
        return np.asarray(ref.inverse_dynamics(q, zeta, traj.zeta_dot(t) + kv * e_dot + kp * e), dtype=float)

    def controller(t, x, y):
        calls[0] += 1
        q = np.array([y[k] for k in q_out])
        zeta = np.array([y[k] for k in v_out])
        return dict(zip(names, law(t, q, zeta)))

    opts = options or SolverOptions("LSODA", 1e-12, 1e-12)
    t0 = time.perf_counter()
    res = simulate(rmap.system, stop, step=step or stop / 200, controller=controller, options=opts,
                   backend=backend)
    wall = time.perf_counter() - t0
    q = _coordinates(res, rmap)
    zeta = _velocities(res, rmap)
    q_d = np.array([traj.q(t) for t in res.time])
    err = np.abs(q - q_d)
    tau = np.array([law(t, q[i], zeta[i]) for i, t in enumerate(res.time)])
    return {"error": float(np.max(err)), "error_t": np.max(err, axis=1), "result": res, "q_d": q_d,
            "tau": tau, "wall": wall, "controller_calls": calls[0], "kp": kp, "kv": kv}


def open_loop_horizon(stability: dict, error_budget: float = 1e-6, local_error: float = 1e-15) -> float:
    """The longest time over which ``growth(t) * local_error`` stays below ``error_budget / 10``.

    ``local_error`` is the size of the errors a double-precision run cannot
    avoid (rounding of states of order 1, a few ulp); the factor 10 is margin.
    With the defaults the horizon ends where ``||Phi(t)||`` passes 1e8: later
    than that, even an exact model computed in double precision leaves the path
    by more than the budget, so open-loop tracking says nothing about the model.
    """
    ts, g = stability["times"], stability["growth"]
    ok = g * local_error <= error_budget / 10
    bad = np.flatnonzero(~ok)
    return float(ts[-1] if bad.size == 0 else ts[max(bad[0] - 1, 0)])


def crosscheck_robot(system: EquationSystem, ref, *, n_points: int = 1000, backend: str = "auto",
                     open_stop: float | None = None, closed_stop: float = 10.0, closed: bool = True,
                     stability_stop: float = 10.0,
                     progress: Callable[[str], None] | None = None) -> RobotCrosscheckReport:
    """Every experiment on one robot, with the figures.

    The open-loop horizon is :func:`open_loop_horizon` of :func:`path_stability`
    over [0, stability_stop] unless ``open_stop`` is given.
    """
    rep = RobotCrosscheckReport()
    say = progress or (lambda s: None)
    rmap = RobotMap(system, ref, backend)
    traj = Fig341Trajectory(ref)
    if n_points:
        say(f"pointwise reduced dynamics at {n_points} random states")
        rep.figures.update({f"pointwise {k}": v for k, v in pointwise(rmap, n_points).items()})
    say(f"linearised dynamics along the desired path, 0-{stability_stop:g} s")
    stab = path_stability(rmap, traj, stability_stop)
    rep.figures[f"open-loop path: largest real eigenvalue on [0, {stability_stop:g} s] [1/s]"] = \
        stab["max_real_eigenvalue"]
    rep.figures["open-loop path: ... at t [s]"] = stab["at"]
    horizon = open_stop if open_stop is not None else open_loop_horizon(stab)
    on = stab["times"] <= horizon + 1e-12
    rep.figures["open-loop path: largest real eigenvalue on [0, horizon] [1/s]"] = float(np.max(stab["eigenvalue"][on]))
    rep.figures["open-loop path: ||Phi(horizon)||"] = float(np.interp(horizon, stab["times"], stab["growth"]))
    rep.figures["open-loop horizon [s]"] = horizon
    rep.results["stability"] = stab
    if horizon > 0:
        say(f"open loop 0-{horizon:g} s under the inverse-dynamics torques")
        ol = open_loop(rmap, traj, horizon, backend=backend)
        rep.figures["open-loop torque fit max rel error"] = ol["torque_fit_rel"]
        rep.figures["open-loop max |q - q_d|"] = ol["error"]
        rep.results["open_loop"] = ol
    if closed:
        say(f"closed loop 0-{closed_stop:g} s, computed torque kp=400 kv=40")
        cl = closed_loop(rmap, traj, closed_stop, backend=backend)
        rep.figures["closed-loop max |q - q_d|"] = cl["error"]
        rep.figures["closed-loop run time [s]"] = cl["wall"]
        rep.results["closed_loop"] = cl
    rep.results["map"] = rmap
    rep.results["trajectory"] = traj
    return rep


# ------------------------------------------------------------------ CLI
def cli_crosscheck(args, progress, *, load, compile_, output_path, backend: str, error) -> int:
    """``bondgraph crosscheck --robot NAME [FILE]``: the experiments of :func:`crosscheck_robot`.

    ``load``, ``compile_``, ``output_path`` and ``error`` are the CLI's own
    helpers (located model errors, checked output names, usage errors).
    """
    from .resources import robots_dir

    spec = ROBOTS[args.robot]
    for flag, given in (("--flow", args.flow is not None), ("--efforts", bool(args.efforts))):
        if given:
            raise error(f"{flag} applies to the finger only, not to --robot {args.robot}", 2)
    path = args.file or str(robots_dir() / spec.file)
    if not Path(path).exists():
        raise error(f"{path}: no such file (give the robot model as FILE)")
    sources = [path] + ([args.reference] if args.reference else [])
    out = (output_path(args.plot, sources, "--plot", (".png", ".svg", ".pdf"))
           if args.plot is not None else None)
    model = load(path, progress, top=args.top)
    with progress.step("loading the Lagrange reference"):
        ref = load_reference(spec, args.reference)
    want_in, want_out = robot_contract(ref)  # before the (long) compile
    check_contract(model, inputs=want_in, outputs=want_out, command=f"crosscheck --robot {args.robot}",
                   contract=f"the names of the robot contract (robots/{spec.file}) for its "
                            f"{len(ref.input_names)}-DOF reference")
    system = compile_(model, progress)
    rep = crosscheck_robot(system, ref, n_points=args.points, backend=backend, closed=not args.no_closed_loop,
                           progress=None if progress.quiet else progress.note)
    print(f"crosscheck of '{system.name}' ({Path(path).name}, {len(ref.input_names)} DOF) against the "
          f"Lagrange reference (thesis 3.2.7.2, Fig 3.41):")
    for line in rep.lines():
        print(f"  {line}")
    if out is not None:
        from .robot_plots import plot_reference_model_error

        key = "closed_loop" if "closed_loop" in rep.results else "open_loop"
        plot_reference_model_error(rep.results[key], rep.results["map"], path=out,
                                   title=f"{system.name}: {key.replace('_', ' ')} (cf. thesis Fig 3.41)")
        progress.note(f"wrote {out}")
    return 0
