"""3D rigid-body building blocks on 3-vector bonds (thesis 3.2.3).

Takes a :class:`~bondgraph.model.Model` and adds the bond-graph structure of
rigid links, revolute joints and Eulerian junction structures (EJS) to it,
in each body's own frame, following thesis Figs 3.29-3.34:

* angular velocity of link i (3.109):  w_i = R_{i,i-1} w_{i-1} + z * qd_i
* COM velocity (3.110):                v_ci = R_{i,i-1} v_i + w_i x r_{i,ci}
* next joint point (3.111):            v_{i+1} = v_ci + w_i x r_{ci,i+1}
* Newton-Euler (3.114) with the EJS-T (w x J w) and EJS-F (w x m v).

The thesis writes ``r~ w`` with ``r~ = -[r]x``; here ``cross(r)`` is the
usual matrix with ``cross(r) @ w = r x w``, so ``r~ = cross(r).T``.

Rotations follow the modified Denavit-Hartenberg convention of the thesis
(3.3)-(3.4): frame i in frame i-1 is ``Rx(alpha) Tx(a) Rz(theta) Tz(d)``.

The ``.bg`` library components (``library/rigid_link.bg`` and friends) are
written with the same structure; this module serves the Python API and the
tests.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import sympy as sp

from .equations import _add, _matmul, _mul, _neg, _scale  # noqa: F401  (sympy-exact fast paths)
from .errors import Diagnostic, ElaborationError
from .model import Element, Model, paused_gc

__all__ = ["cross", "rot_x", "rot_y", "rot_z", "mdh_rotation", "mdh_origin", "LinkPorts",
           "add_ejs_t", "add_ejs_f", "add_base", "add_link", "add_free_end", "add_serial_chain"]


def cross(r: Sequence) -> sp.Matrix:
    """The cross-product matrix: ``cross(r) * w == r x w``."""
    x, y, z = (sp.sympify(c) for c in r)
    return sp.Matrix([[0, _neg(z), y], [z, 0, _neg(x)], [_neg(y), x, 0]])


def rot_x(a) -> sp.Matrix:
    c, s = sp.cos(a), sp.sin(a)
    return sp.Matrix([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a) -> sp.Matrix:
    c, s = sp.cos(a), sp.sin(a)
    return sp.Matrix([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a) -> sp.Matrix:
    c, s = sp.cos(a), sp.sin(a)
    return sp.Matrix([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def mdh_rotation(alpha, theta) -> sp.Matrix:
    """R_{i-1,i}: orientation of frame i in frame i-1 (MDH)."""
    return rot_x(alpha) * rot_z(theta)


def mdh_origin(alpha, a, d) -> sp.Matrix:
    """Origin of frame i in frame i-1 (MDH): Rx(alpha) (a x + d z)."""
    return sp.Matrix([a, -sp.sin(alpha) * d, sp.cos(alpha) * d])


@dataclass
class LinkPorts:
    """The two 3-vector junctions a link offers to the next joint."""

    omega: Element     # 1-junction of the link's angular velocity (its frame)
    velocity: Element  # junction of the next joint point's velocity (its frame); after
    #                    add_link a 1-junction, so several children may share it
    rotation_world: sp.Matrix | None = None  # R_{0,i} symbols (for gravity)


def add_ejs_t(m: Model, name: str, omega_junction: Element, inertia_state: sp.Matrix) -> Element:
    """EJS-T: the gyroscopic torque ``w x (J w)`` as a power-conserving one-port.

    Written as a modulated skew 'resistance' ``e = -[p]x w`` with ``p = J w``
    (the momentum), which is a one-port gyrator: its power ``w . e`` is zero.
    """
    x, y, z = sp.Matrix(inertia_state)
    # -cross(p), written out (sympy's -(-z) is z again: Float negation is exact)
    el = m.R(name, sp.Matrix([[0, z, _neg(y)], [_neg(z), 0, x], [y, _neg(x), 0]]), dim=3,
             causality="resistance", ejs=True)
    m.bond(omega_junction, el)
    return el


def add_ejs_f(m: Model, name: str, velocity_junction: Element, omega: sp.Matrix, mass) -> Element:
    """EJS-F: the gyroscopic force ``w x (m v)``, ``e = m [w]x v``."""
    el = m.R(name, _scale(mass, cross(omega)), dim=3, causality="resistance", ejs=True)
    m.bond(velocity_junction, el)
    return el


def add_base(m: Model, name: str = "base", omega=None, velocity=None) -> LinkPorts:
    """A base (link 0) moving with the given angular and linear velocity (default fixed)."""
    w = m.junction1(f"{name}.w", 3, domain="rot3")
    v = m.junction0(f"{name}.v", 3, domain="trans3")
    sw = m.Sf(f"{name}.Sw", sp.zeros(3, 1) if omega is None else omega, dim=3, domain="rot3")
    sv = m.Sf(f"{name}.Sv", sp.zeros(3, 1) if velocity is None else velocity, dim=3, domain="trans3")
    m.bond(sw, w)
    # a 0-junction with a single flow source: the source sets the velocity
    j = m.junction1(f"{name}.vj", 3, domain="trans3")
    m.bond(sv, j)
    m.bond(j, v)
    return LinkPorts(w, v, sp.eye(3))


def add_link(m: Model, name: str, prev: LinkPorts, *, alpha, a, d, theta_offset=0, mass, com: Sequence,
             inertia, r_next: Sequence, gravity: Sequence | None = (0, 0, -9.81),
             torque: Any = None, velocity: Any = None, angle0: float = 0.0) -> tuple[LinkPorts, sp.Symbol, Any]:
    """Add revolute joint i and link i (thesis Fig 3.34) after ``prev``.

    Parameters
    ----------
    alpha, a, d, theta_offset : MDH row of joint i (alpha_{i-1}, a_{i-1}, d_i).
    mass, com, inertia : link mass, COM in frame i, 3x3 inertia about the COM in frame i.
    r_next : position of the next joint point (frame i+1 origin) in frame i.
    gravity : gravity vector in the world (base) frame, or None.
    torque : expression of the actuator torque (effort source); default 0.
    velocity : expression of the joint velocity (flow source, Fig 3.29b) instead of a torque.

    Returns
    -------
    (ports of link i, joint angle symbol q_i, joint-velocity signal qd_i)
    """
    com = sp.Matrix(com)
    r_next = sp.Matrix(r_next)
    J = sp.Matrix(inertia)
    # --- joint i: scalar actuator junction, rectangular TF onto the z axis
    qj = m.junction1(f"{name}.joint", 1, domain="rotational")
    if velocity is not None:
        act = m.Sf(f"{name}.Sf", velocity, domain="rotational")
    else:
        act = m.Se(f"{name}.tau", 0 if torque is None else torque, domain="rotational")
    m.bond(act, qj)
    qd = m.flow(qj)
    q = m.integrator(f"{name}.q", qd, initial=angle0)
    Rprev_i = m.define(f"{name}.R", mdh_rotation(alpha, q + theta_offset))  # R_{i-1,i}
    Ri_prev = Rprev_i.T
    axis = m.TF(f"{name}.axis", sp.Matrix([[0], [0], [1]]), domain="rotational", domain2="rot3")
    m.bond(qj, axis)
    jw = m.junction0(f"{name}.jw", 3, domain="rot3")      # w_i = R w_{i-1} + z qd
    rw = m.TF(f"{name}.Rw", Ri_prev, orthogonal=True, domain="rot3")
    m.bond(prev.omega, rw)
    m.bond(rw, jw)
    m.bond(axis, jw)
    w = m.junction1(f"{name}.w", 3, domain="rot3")
    m.bond(jw, w)
    # --- rotational dynamics
    Iw = m.I(f"{name}.J", J, dim=3, domain="rot3")
    m.bond(w, Iw)
    omega = m.flow(w)
    add_ejs_t(m, f"{name}.ejsT", w, _matmul(J, omega))
    # --- translational: v_i (in frame i) = R v_i^{i-1}
    rv = m.TF(f"{name}.Rv", Ri_prev, orthogonal=True, domain="trans3")
    m.bond(prev.velocity, rv)
    pc = m.junction0(f"{name}.pc", 3, domain="trans3")   # v_c = v_i + w x r_{i,c}
    m.bond(rv, pc)
    arm_c = m.TF(f"{name}.rc", cross(com).T, domain="rot3", domain2="trans3")  # w -> w x r
    m.bond(w, arm_c)
    m.bond(arm_c, pc)
    vc = m.junction1(f"{name}.vc", 3, domain="trans3")
    m.bond(pc, vc)
    Im = m.I(f"{name}.m", mass * sp.eye(3), dim=3, domain="trans3")
    m.bond(vc, Im)
    add_ejs_f(m, f"{name}.ejsF", vc, omega, mass)
    R0i = None
    if gravity is not None:
        R0i = m.define(f"{name}.R0", prev.rotation_world * Rprev_i) if prev.rotation_world is not None else None
        g0 = sp.Matrix(gravity)
        grav = m.Se(f"{name}.g", _scale(mass, _matmul(R0i.T, g0)), dim=3, domain="trans3")
        m.bond(grav, vc)
    pn = m.junction0(f"{name}.pn", 3, domain="trans3")   # v_next = v_c + w x r_{c,next}
    m.bond(vc, pn)
    arm_n = m.TF(f"{name}.rn", cross(r_next - com).T, domain="rot3", domain2="trans3")
    m.bond(w, arm_n)
    m.bond(arm_n, pn)
    # the mount point: a 1-junction, so that every child bonded to it shares
    # v_next (on the 0-junction pn the children's velocities would add instead)
    pm = m.junction1(f"{name}.pm", 3, domain="trans3")
    m.bond(pn, pm)
    return LinkPorts(w, pm, R0i), q, qd


def add_free_end(m: Model, name: str, ports: LinkPorts) -> None:
    """Terminate a link's next-joint ports with zero wrench."""
    m.bond(ports.omega, m.Se(f"{name}.Tw", sp.zeros(3, 1), dim=3, domain="rot3"))
    m.bond(ports.velocity, m.Se(f"{name}.Fv", sp.zeros(3, 1), dim=3, domain="trans3"))


@paused_gc()  # a 64-link chain allocates ~10^6 sympy objects: see bondgraph.model.paused_gc
def add_serial_chain(m: Model, chain: dict, *, prefix: str = "link", torques: Sequence | None = None,
                     velocities: Sequence | None = None, base: LinkPorts | None = None,
                     outputs: bool = True, free_end: bool = True) -> list[tuple]:
    """Build a whole MDH chain from a parameter dict (the ``finger.json`` schema).

    Joint i gets the actuator torque ``torques[i]`` (or velocity source
    ``velocities[i]``); outputs ``q{i+1}`` and ``w{i+1}`` are declared.

    ``base`` carries the angular velocity and the velocity of the frame-0
    origin (frame 0); the first row's ``a`` and ``d`` place the frame-1 origin
    at ``mdh_origin(alpha, a, d)`` in frame 0, so joint 1 receives
    ``v_0 + w_0 x p01``.  ``base.omega`` must be a 1-junction (common flow).
    With ``free_end=False`` the last link's ports are left open, e.g. to carry
    another chain (pass ``out[-1][0]`` as its ``base``).

    Raises
    ------
    bondgraph.errors.ElaborationError
        If a joint's ``parent`` is not the previous joint (only serial chains).
    """
    moving_base = base is not None
    base = base or add_base(m, f"{prefix}0")
    gravity = chain.get("gravity", (0, 0, -9.81))
    joints = chain["joints"]
    bad = [Diagnostic(f"joints[{i}] ({jd.get('name', i)}): parent {jd['parent']} is not the previous "
                      f"joint {i - 1}; add_serial_chain builds serial chains only",
                      path=f"joints[{i}].parent")
           for i, jd in enumerate(joints) if "parent" in jd and jd["parent"] != i - 1]
    if bad:
        raise ElaborationError(diagnostics=bad)
    out = []
    prev = base
    if joints and moving_base:     # at a fixed base (w_0 = v_0 = 0) the term is zero
        first = joints[0]
        p01 = mdh_origin(first.get("alpha", 0.0), first.get("a", 0.0), first.get("d", 0.0))
        if any(c != 0 for c in p01):
            v1 = m.junction0(f"{prefix}0.v1", 3, domain="trans3")   # v_0 + w_0 x p01
            arm = m.TF(f"{prefix}0.p01", cross(p01).T, domain="rot3", domain2="trans3")
            m.bond(base.omega, arm)
            m.bond(arm, v1)
            m.bond(base.velocity, v1)
            prev = LinkPorts(base.omega, v1, base.rotation_world)
    for i, jd in enumerate(joints):
        if i + 1 < len(joints):
            nxt = joints[i + 1]
        else:
            nxt = chain.get("tip", {"alpha": 0.0, "a": 0.0, "d": 0.0})
        r_next = mdh_origin(nxt.get("alpha", 0.0), nxt.get("a", 0.0), nxt.get("d", 0.0))
        kw = {}
        if velocities is not None:
            kw["velocity"] = velocities[i]
        elif torques is not None:
            kw["torque"] = torques[i]
        ports, q, qd = add_link(
            m, f"{prefix}{i + 1}", prev, alpha=jd["alpha"], a=jd["a"], d=jd.get("d", 0.0),
            theta_offset=jd.get("theta_offset", 0.0), mass=jd["mass"], com=jd["com"],
            inertia=jd["inertia"], r_next=r_next, gravity=gravity, **kw)
        if outputs:
            m.output(f"q{i + 1}", q)
            m.output(f"w{i + 1}", qd)
        out.append((ports, q, qd))
        prev = ports
    if free_end:
        add_free_end(m, f"{prefix}{len(joints)}.end", prev)
    return out
