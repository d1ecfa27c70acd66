"""URDF export: the kinematic and inertial tree of a mechanical bond graph.

Stage: :class:`~bondgraph.model.Model` (the flat graph) in, URDF text out
(``bondgraph export-urdf FILE -o robot.urdf``).

The flat model keeps no component types, so the tree is recovered from the
bond graph itself, by what its elements do to velocities; no element name
is needed and any arrangement of the library parts (``RevoluteJoint``,
``RigidLink``, ``MDHChain``, ``MDHTree``, ``PalmMount``, ``Mount``, ...) or
of hand-built equivalents is read the same way.

Method (evaluated at q = 0, every integrator at zero)
------------------------------------------------------
Every bond flow of the mechanical part is labelled as a linear function of
the twist xi_k = (w_k, v_k) of one body k (angular velocity and velocity of
its origin, both in its own frame) and of the joint rates::

    f = A xi_k + sum_j c_j qd_j        (A: dim x 6, c_j: dim)

* seeds: a zero ``Sf`` on a ``rot3`` (``trans3``) bond is the fixed base,
  A = [I 0] ([0 I]); a ``TF`` from a scalar flow to a 3-vector (the joint
  axis, ``RevoluteJoint.axis``) makes its scalar flow a new joint rate;
* 1-junctions copy the label, 0-junctions add labels (signed by the bond
  directions), a TF multiplies by its modulus (a modulated TF, such as the
  joint rotation R(q)^T, by its value at q = 0);
* an angular velocity A = [R^T 0] plus one joint rate c = axis is a new body
  whose frame has orientation R in its parent; its origin is the parent
  point whose velocity is first added to the new body's (the joint frame's
  origin, ``RevoluteJoint.v``), so the joint is the URDF joint with
  ``origin`` (that point, R) and ``axis``;
* a scalar TF between two joint rates (the hand's ring/little coupling)
  makes a ``mimic`` joint;
* every ``I`` element on a labelled 3-vector bond adds A^T M A to its body's
  spatial inertia, from which mass, COM and inertia about the COM (link
  frame, URDF convention) follow;
* gravity: the 3-vector ``Se`` forces on a body are checked to be m g, with
  the same g in the base frame for every body; a fixed ``world`` joint turns
  the base so that g points along -z (the URDF convention).

Checks made on the way: a modulated rotation must be R(0) Rot(axis, q) in
its joint angle q (else the URDF joint would be a different one), labels met
twice must agree and a 0-junction whose flows are all known must add up (no
closed loops), and every mass must belong to a body of the tree.  Anything else is a located :class:`~bondgraph.errors.ExportError`.

A mobile root: without a fixed base, an angular velocity made of several
rates through constant TFs (``DiffDrivePlatform``: the axle velocities of its
wheels, (3.28)) is the root body; its origin velocity is the first point
velocity made of the same rates.  It is written as a ``planar`` joint of a
``world`` link (the base frame at q = 0), and each rate as a wheel: a
``continuous`` joint at the hub (the point the other rates leave at rest),
axis z x (hub velocity direction), with the wheel's mass and its spin
inertia (the rotational inertias on the wheel angle's flow).  The rolling
constraint itself cannot be said in URDF (a comment says so).

Not in the URDF: joint limits (the model has none: joints are
``continuous``), rotor inertias on joint drives, springs and dampers.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from xml.sax.saxutils import quoteattr

import numpy as np
import sympy as sp

from ..errors import ExportError
from ..model import Bond, Element, Model

__all__ = ["UrdfBody", "UrdfJoint", "UrdfTree", "urdf_tree", "render_urdf", "export_urdf", "write_urdf"]

TOL = 1e-9


@dataclass
class _Label:
    body: int | None               # None: joint rates only
    A: np.ndarray                  # dim x 6, on the body's twist
    c: dict                        # leader joint index -> dim vector
    src: frozenset = frozenset()   # axis TFs whose joint rate is in c

    def close(self, other: "_Label") -> bool:
        if self.body != other.body:
            return False
        scale = max(1.0, np.abs(self.A).max(), np.abs(other.A).max())
        if np.abs(self.A - other.A).max() > TOL * scale:
            return False
        for k in set(self.c) | set(other.c):
            a = self.c.get(k, 0 * self.A[:, 0])
            b = other.c.get(k, 0 * self.A[:, 0])
            if np.abs(a - b).max() > TOL * scale:
                return False
        return True


@dataclass
class UrdfJoint:
    name: str
    axis: np.ndarray               # in the child link frame
    leader: int                    # index of the joint whose rate drives it
    multiplier: float              # qd = multiplier * qd_leader (1 for a leader)
    element: Element               # the axis TF
    leads: bool = True             # its own rate (not a mimic)
    integrator: str | None = None
    kind: str = "continuous"       # continuous | planar | wheel


@dataclass
class UrdfBody:
    name: str
    parent: int | None
    R: np.ndarray                  # orientation in the parent frame
    p: np.ndarray | None           # origin in the parent frame
    joint: UrdfJoint | None
    inertia: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))
    wrench: np.ndarray = field(default_factory=lambda: np.zeros(6))
    members: list = field(default_factory=list)
    # a mobile root: its twist per leader rate, w (3) and v (3, None until found)
    mobile: dict | None = None
    rolling: float = 0.0           # a wheel's radius


@dataclass
class UrdfTree:
    """The recovered tree: bodies[0] is the fixed base (or the world of a mobile root);
    gravity in its frame, or None when the forces are not one uniform field."""

    name: str
    bodies: list
    gravity: np.ndarray | None
    skipped: list
    warnings: list = field(default_factory=list)


def _domain(b: Bond) -> str | None:
    for port in (b.tail, b.head):
        d = port.domain or port.element.domain
        if d is not None:
            return d
    return None


def _bonds(el: Element) -> list:
    """The bonds of ``el`` in the model, without the virtual ones (index -1) that
    :func:`~bondgraph.causality.assign_causality` leaves on junctions for Karnopp's
    generalised velocities: those belong to the causal graph, not to the mechanism."""
    return [b for b in el.bonds if b.index >= 0]


def _as_model(obj) -> Model:
    """The flat graph of a Model, a CausalGraph or an EquationSystem (they hold it as ``.model``)."""
    if isinstance(obj, Model):
        return obj
    inner = getattr(obj, "model", None)
    if isinstance(inner, Model):
        return inner
    raise ExportError(f"cannot recover a URDF tree from a {type(obj).__name__}: give a Model "
                      "(bondgraph.load_model), a CausalGraph (assign_causality) or an EquationSystem")


def _fail(message: str, where=None):
    span = getattr(where, "span", None) if where is not None else None
    raise ExportError(message, span=span)


class _Numbers:
    """Numeric values of element moduli with every integrator at a given value."""

    def __init__(self, model: Model):
        self.model = model
        self.base = {p.symbol: sp.Float(p.value) for p in model.parameters.values()}
        self.int_syms = {}
        for it in model.integrators.values():
            syms = it.symbol if isinstance(it.symbol, sp.MatrixBase) else [it.symbol]
            for s in syms:
                self.int_syms[s] = it.name
        self.at({})

    def at(self, q: dict) -> None:
        sub = dict(self.base)
        for s in self.int_syms:
            sub[s] = sp.Float(q.get(s, 0.0))
        for syms, exprs, _ in self.model.definitions.values():
            vals = exprs.xreplace(sub)
            for s, v in zip(syms, vals):
                sub[s] = v
        self.sub = sub

    def matrix(self, el: Element, what: str = "modulus") -> np.ndarray:
        v = el.value.xreplace(self.sub)
        try:
            return np.array(v.evalf(), dtype=float)
        except (TypeError, ValueError):
            free = sorted(str(s) for s in v.free_symbols)[:3]
            _fail(f"the {what} of {el.kind} '{el.name}' is not constant in the mechanical tree "
                  f"(depends on {', '.join(free)})", el)

    def force(self, el: Element) -> np.ndarray:
        """A source's value with the inputs and t at zero (gravity is what is read)."""
        v = el.value.xreplace(self.sub)
        v = v.xreplace({s: 0 for s in v.free_symbols if s.name in self.model.inputs or s == self.model.t})
        try:
            return np.array(v.evalf(), dtype=float).reshape(-1)
        except (TypeError, ValueError):
            return np.zeros(el.dim)

    def depends(self, el: Element) -> set:
        """The integrators the element's value depends on (through signals)."""
        if not hasattr(self, "_deps"):
            # definitions come in order, each using only earlier ones: one pass
            self._deps = {s: frozenset([s]) for s in self.int_syms}
            for syms, exprs, _ in self.model.definitions.values():
                for sym, e in zip(syms, exprs):
                    self._deps[sym] = frozenset().union(
                        *[self._deps.get(x, frozenset()) for x in e.free_symbols])
        out = set()
        for s in el.value.free_symbols:
            out |= self._deps.get(s, frozenset())
        return out


def _skew(r) -> np.ndarray:
    x, y, z = r
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _unskew(m) -> np.ndarray:
    return np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]]) / 2


def _rot(axis, angle) -> np.ndarray:
    a = np.asarray(axis, float)
    K = _skew(a)
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _is_rotation(m) -> bool:
    return m.shape == (3, 3) and np.abs(m.T @ m - np.eye(3)).max() < 1e-9 and np.linalg.det(m) > 0


class _Builder:
    def __init__(self, model: Model):
        self.m = model
        self.num = _Numbers(model)
        self.labels: dict[int, _Label] = {}
        self.bodies: list[UrdfBody] = []
        self.joints: list[Element] = []        # the axis TF of each independent rate (leader)
        self.work: list[Element] = []
        self.modulated: list = []              # (TF, output bond)
        self.fixed = True
        self.closed: set = set()
        self.forces: list = []                 # (body, s A^T, Se): the wrench of each force
        self.tf_vals: dict[str, np.ndarray] = {}

    # -------------------------------------------------------------- labels
    def tf(self, el: Element) -> np.ndarray:
        if el.name not in self.tf_vals:
            self.tf_vals[el.name] = self.num.matrix(el)
            if self.num.depends(el):
                self.modulated.append(el)
        return self.tf_vals[el.name]

    def assign(self, b: Bond, lab: _Label, where: Element) -> None:
        old = self.labels.get(b.index)
        if old is not None:     # compared before any new body is made of it
            if not self.agree(old, lab):
                _fail(f"'{where.name}': the velocities around it close a kinematic loop or "
                      "constrain the tree (two different velocities on one bond); a URDF tree "
                      "cannot hold it", where)
            return
        lab = self.birth(lab, where, _domain(b))
        self.labels[b.index] = lab
        self.work.append(b.tail.element)
        self.work.append(b.head.element)

    def agree(self, a: _Label, b: _Label) -> bool:
        try:
            x, y = self.common([a, b])
        except ExportError:
            return False
        return x.close(y)

    def path(self, k: int | None) -> list:
        out = []
        while k is not None:
            out.append(k)
            k = self.bodies[k].parent
        return out[::-1]

    def common(self, labs: list) -> list:
        """The labels re-expressed on the deepest body (all on one branch)."""
        bodies = [lab.body for lab in labs if lab.body is not None]
        if not bodies:
            return labs
        deep = max(bodies, key=lambda k: len(self.path(k)))
        chain = self.path(deep)
        mob = next((k for k in chain if self.bodies[k].mobile), None)
        if mob is not None:
            labs = [self.root_velocity(lab, mob) for lab in labs]
        out = []
        for lab in labs:
            if lab.body is None or lab.body == deep:
                out.append(lab)
                continue
            if lab.body not in chain:
                raise ExportError("velocities of two bodies on different branches are added")
            for k in chain[chain.index(lab.body) + 1:]:
                lab = self.down(lab, k)
            out.append(lab)
        return out

    def root_velocity(self, lab: _Label, k: int) -> _Label:
        """A point velocity made of the mobile root's rates only: the root origin's."""
        root = self.bodies[k].mobile
        if lab.body is not None or not lab.c or lab.A.shape[0] != 3 or not set(lab.c) <= set(root):
            return lab
        if any(v is None for _, v in root.values()):
            if any(v is not None for _, v in root.values()):
                raise ExportError("the mobile base's velocity is only partly known")
            for j in root:
                root[j][1] = lab.c.get(j, np.zeros(3)).copy()
        ok = all(np.abs(lab.c.get(j, np.zeros(3)) - v).max() < TOL for j, (_, v) in root.items())
        if not ok:
            return lab
        return _Label(k, np.hstack([np.zeros((3, 3)), np.eye(3)]), {})

    def down(self, lab: _Label, k: int) -> _Label:
        """A label on body k's parent, re-expressed on body k."""
        body = self.bodies[k]
        if body.mobile:
            raise ExportError("a velocity of the world added to the mobile base's")
        R = body.R
        right = lab.A[:, 3:]
        if body.p is None:
            if np.abs(right).max() < TOL:
                p = np.zeros(3)
            else:
                if right.shape[0] != 3 or not _is_rotation(right.T):
                    raise ExportError("a point velocity expressed in a turned frame")
                # A = Q [skew(r)^T, I]: the parent point r, the joint frame's origin
                body.p = _unskew((right.T @ lab.A[:, :3]).T)
                p = body.p
        else:
            p = body.p
        X = np.zeros((6, 6))
        X[:3, :3] = R.T
        X[3:, :3] = R.T @ _skew(p).T
        X[3:, 3:] = R.T
        Xi = np.linalg.inv(X)
        A = lab.A @ Xi
        c = {j: v.copy() for j, v in lab.c.items()}
        jt = body.joint
        S = np.concatenate([jt.axis * jt.multiplier, np.zeros(3)])
        c[jt.leader] = c.get(jt.leader, np.zeros(A.shape[0])) - A @ S
        c = {j: v for j, v in c.items() if np.abs(v).max() > TOL}
        return _Label(k, A, c, lab.src - {jt.element.name})

    def birth(self, lab: _Label, where: Element, domain: str | None = None) -> _Label:
        """An angular velocity [R^T 0] xi_k + axis qd: a new body."""
        if (lab.body is None and domain == "rot3" and len(lab.c) >= 2 and not self.fixed
                and not any(bd.mobile for bd in self.bodies)):
            # no fixed base, and several rates make one angular velocity: a mobile root
            # (DiffDrivePlatform: the wheels' rates through its constraint TFs)
            root = UrdfBody("", 0, np.eye(3), np.zeros(3),
                            UrdfJoint("", np.array([0.0, 0.0, 1.0]), -1, 1.0, where, kind="planar"))
            root.mobile = {j: [v.copy(), None] for j, v in lab.c.items()}
            self.bodies.append(root)
            return _Label(len(self.bodies) - 1, np.hstack([np.eye(3), np.zeros((3, 3))]), {})
        if lab.body is None or not lab.c or lab.A.shape[0] != 3:
            return lab
        if np.abs(lab.A[:, 3:]).max() > TOL or not _is_rotation(lab.A[:, :3]):
            return lab
        if len(lab.src) != 1 or len(lab.c) != 1:
            _fail(f"'{where.name}': two joint rates add on one angular velocity; give each joint "
                  "its own body (a massless link) to export it", where)
        (leader, vec), = lab.c.items()
        axis_el = self.m.elements[next(iter(lab.src))]
        b1 = axis_el.ports[0].bond
        s1 = 1.0 if b1.points_into(axis_el) else -1.0
        mult = s1 * float(self.labels[b1.index].c[leader][0])
        axis = vec / mult
        if abs(np.linalg.norm(axis) - 1) > 1e-9:
            _fail(f"the joint axis of '{axis_el.name}' is not a unit vector ({axis.tolist()}): "
                  "a URDF joint cannot hold a gear ratio on its axis", axis_el)
        jt = UrdfJoint("", axis, leader, mult, axis_el, axis_el is self.joints[leader])
        self.bodies.append(UrdfBody("", lab.body, lab.A[:, :3].T, None, jt))
        return _Label(len(self.bodies) - 1, np.hstack([np.eye(3), np.zeros((3, 3))]), {})

    # ---------------------------------------------------------- propagate
    def run(self) -> None:
        while self.work:
            el = self.work.pop()
            if el.kind in ("0", "1"):
                self.junction(el)
            elif el.kind == "TF":
                self.two_port(el)

    def junction(self, el: Element) -> None:
        bonds = _bonds(el)
        known = [b for b in bonds if b.index in self.labels]
        if not known:
            return
        if el.kind == "1":
            lab = self.labels[known[0].index]
            for b in bonds:
                self.assign(b, lab, el)
            return
        unknown = [b for b in bonds if b.index not in self.labels]
        if not unknown and el.name not in self.closed:
            self.closed.add(el.name)
            self.check_sum(el)
        if len(unknown) != 1:
            return
        u = unknown[0]
        sign = {b.index: (1.0 if b.points_into(el) else -1.0) for b in bonds}
        labs = [self.labels[b.index] for b in known]
        try:
            labs = self.common(labs)
        except ExportError as e:
            _fail(f"'{el.name}': {e.message}", el)
        body = next((x.body for x in labs if x.body is not None), None)
        A = np.zeros((el.dim, 6))
        c: dict = {}
        src = frozenset()
        for b, lab in zip(known, labs):
            s = -sign[b.index] / sign[u.index]
            A = A + s * lab.A
            for j, v in lab.c.items():
                c[j] = c.get(j, 0) + s * v
            src = src | lab.src
        c = {j: v for j, v in c.items() if np.abs(v).max() > TOL}
        self.assign(u, _Label(body, A, c, src), el)

    def check_sum(self, el: Element) -> None:
        """Every bond of a 0-junction is known: their flows must add up to zero."""
        rates = set().union(*[set(bd.mobile) for bd in self.bodies if bd.mobile])
        if any(self.labels[b.index].body is None and set(self.labels[b.index].c) & rates
               for b in _bonds(el)):
            return   # the mobile root's own rates: (3.28) itself, which defines the root
        try:
            labs = self.common([self.labels[b.index] for b in _bonds(el)])
        except ExportError:
            labs = None
        if labs is not None:
            tot = _Label(labs[0].body, 0 * labs[0].A, {})
            for b, lab in zip(_bonds(el), labs):
                s = 1.0 if b.points_into(el) else -1.0
                tot.A = tot.A + s * lab.A
                for j, v in lab.c.items():
                    tot.c[j] = tot.c.get(j, 0) + s * v
            zero = _Label(tot.body, 0 * tot.A, {})
            if tot.close(zero):
                return
        _fail(f"'{el.name}': the velocities on this 0-junction do not add up (a closed kinematic "
              "loop, or two bodies bonded where velocities add); a URDF tree cannot hold it", el)

    def two_port(self, el: Element) -> None:
        b1, b2 = el.ports[0].bond, el.ports[1].bond
        if b1 is None or b2 is None:
            return
        M = self.tf(el)
        s1 = 1.0 if b1.points_into(el) else -1.0
        s2 = 1.0 if not b2.points_into(el) else -1.0
        if b1.index in self.labels:
            lab = self.labels[b1.index]
            k = s1 * s2
            src = lab.src | ({el.name} if M.shape == (3, 1) else frozenset())
            out = _Label(lab.body, k * M @ lab.A, {j: k * M @ v for j, v in lab.c.items()}, src)
            if lab.body is None and not out.c:
                return
            self.assign(b2, out, el)    # checks the label already there, if any
        elif b2.index in self.labels and b1.index not in self.labels:
            if M.shape[0] != M.shape[1] or abs(np.linalg.det(M)) < 1e-12:
                return
            Mi = np.linalg.inv(M)
            lab = self.labels[b2.index]
            k = s1 * s2
            self.assign(b1, _Label(lab.body, k * Mi @ lab.A, {j: k * Mi @ v for j, v in lab.c.items()},
                                   lab.src), el)

    # --------------------------------------------------------------- seeds
    def seed(self) -> None:
        els = list(self.m.elements.values())
        base = [e for e in els if e.kind == "Sf" and e.dim == 3 and _bonds(e)
                and (e.domain or e.ports[0].domain) in ("rot3", "trans3")]
        zero = {e.name: np.abs(self.num.matrix(e, "value")).max() < TOL for e in base}
        for e in base:
            if not zero[e.name]:
                _fail(f"'{e.name}' prescribes a moving base; export-urdf needs a fixed base "
                      "(zero velocity sources, FixedBase) or nothing", e)
        rot = [e for e in base if (e.domain or e.ports[0].domain) == "rot3"]
        lin = [e for e in base if (e.domain or e.ports[0].domain) == "trans3"]
        if len(rot) > 1 or len(lin) > 1:
            _fail(f"several fixed bases ({', '.join(e.name for e in rot + lin)}); export-urdf "
                  "needs one (bond every tree to the same FixedBase)", (rot + lin)[1])
        name = (rot or lin)[0].name.rpartition(".")[0] if rot or lin else ""
        self.fixed = bool(rot or lin)
        self.bodies.append(UrdfBody(name or ("base" if self.fixed else "world"), None, np.eye(3),
                                    np.zeros(3), None))
        for e, A in ((rot, np.hstack([np.eye(3), np.zeros((3, 3))])),
                     (lin, np.hstack([np.zeros((3, 3)), np.eye(3)]))):
            for x in e:   # the base's (zero) twist, whatever the bond's direction
                self.assign(_bonds(x)[0], _Label(0, A, {}), x)
        self.run()
        for el in els:
            if el.kind != "TF" or el.value is None or el.value.shape != (3, 1):
                continue
            b = el.ports[0].bond
            if b is None or el.ports[1].bond is None or b.index in self.labels:
                continue
            self.joints.append(el)
            leader = len(self.joints) - 1
            s = 1.0 if b.points_into(el) else -1.0   # the joint rate along the TF's input
            self.assign(b, _Label(None, np.zeros((1, 6)), {leader: np.array([s])}), el)
            self.run()


def _integrator_of(model: Model, b: "_Builder", jt: UrdfJoint):
    """The integrator of the joint angle (d/dt = a flow of the joint's drive) and its
    rate on the leader's rate, or (None, 0)."""
    b1 = jt.element.ports[0].bond
    drive = b1.tail.element if b1.head.element is jt.element else b1.head.element
    bonds = {bd.flow[0]: bd for bd in [b1] + _bonds(drive) if bd.dim == 1}
    for it in model.integrators.values():
        bd = bonds.get(it.expr) if isinstance(it.expr, sp.Symbol) else None
        lab = b.labels.get(bd.index) if bd is not None else None
        if lab is not None and lab.body is None and set(lab.c) == {jt.leader}:
            return it, float(lab.c[jt.leader][0])
    return None, 0.0


def urdf_tree(model: Model) -> UrdfTree:
    """Recover the kinematic and inertial tree of ``model`` (see the module docstring).

    ``model`` may also be the :class:`~bondgraph.causality.CausalGraph` or the
    :class:`~bondgraph.equations.EquationSystem` of a model: the tree is that
    of its flat graph, the same before and after causality assignment.
    """
    model = _as_model(model)
    b = _Builder(model)
    b.seed()
    if len(b.bodies) == 1 and b.joints and not b.fixed:
        _fail(f"model '{model.name}' has revolute joints but no base: bond the base ports of its "
              "tree to a FixedBase (zero rot3/trans3 flow sources) or to a DiffDrivePlatform", model)
    if len(b.bodies) == 1:
        _fail(f"model '{model.name}' has no mechanical tree: no revolute joint (a TF from a joint "
              "rate to a rot3 angular velocity) on a fixed base (zero rot3/trans3 flow sources, "
              "FixedBase); export-urdf exports RevoluteJoint/RigidLink trees (MDHChain, MDHTree, "
              "Finger, Hand)", model)
    for k, body in enumerate(b.bodies[1:], start=1):
        if body.p is None:
            _fail(f"the origin of the body moved by '{body.joint.element.name}' is not fixed by any "
                  "point velocity of its parent (is the joint's v_prev bonded to a 0-junction that "
                  "has other children? velocities add there)", body.joint.element)
    skipped = []
    mob = next((k for k, bd in enumerate(b.bodies) if bd.mobile), None)
    wheel_parts = []
    # inertias and forces
    for el in model.elements.values():
        if el.kind not in ("I", "Se") or not _bonds(el):
            continue
        bond = _bonds(el)[0]
        lab = b.labels.get(bond.index)
        if lab is None:
            if el.kind == "I" and el.dim == 3:
                _fail(f"'{el.name}' is a 3-D inertia not connected to the tree on the fixed base "
                      "(a free or mobile body); export-urdf cannot place it", el)
            continue
        if lab.c:
            if (lab.body is None and mob is not None and el.kind == "I" and el.dim == 1
                    and len(lab.c) == 1 and set(lab.c) <= set(b.bodies[mob].mobile)):
                wheel_parts.append((el, lab))
                continue
            if lab.body is None:
                if el.kind == "I" and el.dim == 3:
                    _fail(f"'{el.name}' moves with joint rates but belongs to no body on the fixed "
                          "base: a mobile base (DiffDrivePlatform) is not exported yet", el)
                if el.kind == "I":
                    skipped.append(f"{el.name}: inertia on a joint drive (rotor), not in URDF")
                continue
            _fail(f"'{el.name}' does not move with one rigid body of the tree", el)
        if el.kind == "I":
            if el.law is not None or el.value is None:
                _fail(f"'{el.name}' has a nonlinear law: export-urdf needs a constant inertia", el)
            M = b.num.matrix(el, "inertance")
            b.bodies[lab.body].inertia += lab.A.T @ M @ lab.A
            b.bodies[lab.body].members.append(el.name)
        else:
            e = b.num.force(el)
            if np.abs(e).max() == 0:
                continue
            s = 1.0 if not bond.points_into(el) else -1.0
            b.bodies[lab.body].wrench += s * lab.A.T @ e
            b.forces.append((lab.body, s * lab.A.T, el))
    if mob is not None:
        _wheels(model, b, mob, wheel_parts)
    qs = _check_modulated(model, b)      # leaves the values at a random configuration
    _name(model, b)
    gravity = _gravity(b)
    warnings = []
    if gravity is None and any(np.abs(bd.wrench).max() > 0 for bd in b.bodies):
        warnings.append("the model's forces on its bodies are not the weights m g of one uniform "
                        "gravity field at q = 0; the URDF says nothing about gravity")
    elif gravity is not None:
        # the same field at another configuration: R0 signals that follow the tree
        wrench = {k: np.zeros(6) for k in range(len(b.bodies))}
        for k, AT, el in b.forces:
            wrench[k] = wrench[k] + AT @ b.num.force(el)
        g_q = _gravity(b, {k: jt_angle(b.bodies[k], qs) for k in range(1, len(b.bodies))}, wrench)
        if g_q is None or np.abs(g_q - gravity).max() > 1e-9 * max(1.0, np.abs(gravity).max()):
            warnings.append("the model's gravity forces follow the tree at q = 0 but not at another "
                            "configuration: a body's world orientation (R0, R_base, R_palm of a "
                            "mounted tree) does not turn with the joints that carry it")
    b.num.at({})
    return UrdfTree(model.name, b.bodies, gravity, skipped, warnings)


def jt_angle(body: "UrdfBody", qs: dict) -> float:
    """A body's joint angle for the leader angles ``qs`` (0 for the root and wheels)."""
    jt = body.joint
    if jt is None or jt.kind != "continuous":
        return 0.0
    return jt.multiplier * qs[jt.leader]


def _wheels(model: Model, b: _Builder, mob: int, parts: list) -> None:
    """The wheels of a mobile root: one per rate of its twist (the axle velocities).

    Wheel k's hub is the point of the root plane z = 0 that the other rates
    leave at rest; its forward direction d_k is the hub's velocity per unit
    rate k.  The wheel angle is the integrator of a rotational flow rho v_k:
    radius 1/|rho|, axis sign(rho) z x d_k (rolling: v_hub = r theta' (a x z)).
    Rotational inertias on rho_e v_k are its spin inertia, translational ones
    its mass at the hub.
    """
    root = b.bodies[mob]
    if any(v is None for _, v in root.mobile.values()):
        _fail("the velocity of the mobile base's origin is not found (no trans3 velocity made of "
              "its wheel rates)", root.joint.element)
    leaders = list(root.mobile)
    W = {j: root.mobile[j][0] for j in leaders}
    V = {j: root.mobile[j][1] for j in leaders}
    planar = all(np.abs(W[j][:2]).max() < TOL and abs(V[j][2]) < TOL for j in leaders)
    root.joint.kind = "planar" if planar else "floating"
    if not planar or len(leaders) < 2:
        _fail("the mobile base does not move in the plane z = 0 of its frame with two or more "
              "wheel rates: export-urdf writes a planar root with wheels only", root.joint.element)
    flows = {it.expr: it for it in model.integrators.values() if isinstance(it.expr, sp.Symbol)}
    for k in leaders:
        rows = np.vstack([_skew(W[j])[:, :2] for j in leaders if j != k])
        rhs = np.concatenate([-V[j] for j in leaders if j != k])
        r2 = np.linalg.lstsq(rows, rhs, rcond=None)[0]
        hub = np.array([r2[0], r2[1], 0.0])
        d = V[k] + np.cross(W[k], hub)
        if np.abs(rows @ r2 - rhs).max() > 1e-9 or abs(np.linalg.norm(d) - 1) > 1e-9 or abs(d[2]) > 1e-9:
            _fail("the wheel rates of the mobile base are not those of wheels rolling on the plane "
                  "(no hub point found)", b.joints[k])
        angle = None
        for bond in model.bonds:
            lab = b.labels.get(bond.index)
            if (bond.dim == 1 and lab is not None and lab.body is None and set(lab.c) == {k}
                    and bond.flow[0] in flows and _domain(bond) == "rotational"):
                angle = (flows[bond.flow[0]], float(lab.c[k][0]))
                break
        if angle is None:
            _fail("a wheel of the mobile base has no wheel angle (an integrated rotational flow)",
                  b.joints[k])
        it, rho = angle
        axis = math.copysign(1.0, rho) * np.cross([0.0, 0.0, 1.0], d)
        jt = UrdfJoint("", axis, k, 1.0, b.joints[k], True, it.name, "wheel")
        body = UrdfBody("", mob, np.eye(3), hub, jt)
        spin = mass = 0.0
        for el, lab in parts:
            if set(lab.c) != {k}:
                continue
            x = float(lab.c[k][0])
            val = float(b.num.matrix(el, "inertance")[0, 0])
            dom = el.domain or el.ports[0].domain or _domain(_bonds(el)[0])
            if dom == "rotational":
                spin += val * (x / rho) ** 2
            elif dom == "translational":
                mass += val * x ** 2
            else:
                _fail(f"'{el.name}' moves with a wheel rate but is neither rotational nor "
                      "translational: export-urdf cannot place it", el)
            body.members.append(el.name)
        # spatial inertia about the hub (wheel frame = root frame): spin about the axis, mass
        body.inertia[:3, :3] = spin * np.outer(axis, axis)
        body.inertia[3:, 3:] = mass * np.eye(3)
        body.rolling = 1.0 / abs(rho)
        b.bodies.append(body)


def _check_modulated(model: Model, b: _Builder) -> dict:
    """Each modulated TF must turn by Rot(axis, q) with q its own joint's angle."""
    rng = np.random.default_rng(12345)
    integ, rate = {}, {}
    for body in b.bodies[1:]:
        if body.joint.kind != "continuous":
            continue
        it, v = _integrator_of(model, b, body.joint)
        body.joint.integrator = it.name if it is not None else None
        if it is not None:
            integ[it.symbol] = body.joint
            rate[it.symbol] = v
    qs = {j: float(rng.uniform(-2, 2)) for j in range(len(b.joints))}
    qval = {s: rate[s] * qs[jt.leader] for s, jt in integ.items()}
    b.num.at(qval)
    for el in b.modulated:
        deps = b.num.depends(el)
        if len(deps) != 1 or next(iter(deps)) not in integ:
            _fail(f"the modulus of '{el.name}' depends on {', '.join(sorted(map(str, deps)))}: "
                  "export-urdf reads a rotation modulated by its own joint angle only", el)
        s = next(iter(deps))
        jt = integ[s]
        child = next(k for k, bd in enumerate(b.bodies) if bd.joint is jt)
        M0 = b.tf_vals[el.name]
        Mq = b.num.matrix(el)
        out = b.labels.get(el.ports[1].bond.index)
        if out is None or M0.shape != (3, 3):
            _fail(f"'{el.name}': a modulated two-port export-urdf cannot read", el)
        # the frame of the TF's output, in the child's frame: Q^T (A = Q [..])
        blk = out.A[:, :3] if np.abs(out.A[:, 3:]).max() < TOL else out.A[:, 3:]
        if out.body == child:
            Q = blk
        elif out.body == b.bodies[child].parent:
            Q = blk @ b.bodies[child].R
        else:
            _fail(f"'{el.name}': a joint rotation away from its joint", el)
        u = Q @ jt.axis
        want = _rot(u, jt.multiplier * qs[jt.leader]).T
        if not _is_rotation(M0) or np.abs(Mq @ M0.T - want).max() > 1e-8:
            _fail(f"'{el.name}' is not a rotation by its joint angle about the joint axis: the "
                  "joint cannot be written as a URDF revolute joint", el)
    return qs


def _safe(name: str) -> str:
    out = name.replace("].", "_").replace("[", "_").replace("]", "").replace(".", "_")
    return out or "link"


def _name(model: Model, b: _Builder) -> None:
    outputs = {}
    for o in model.outputs.values():
        if o.expr.shape == (1, 1) and isinstance(o.expr[0, 0], sp.Symbol):
            outputs.setdefault(o.expr[0, 0].name, []).append(o.name)
    used = set()

    def unique(n):
        base, k = n, 2
        while n in used:
            n = f"{base}_{k}"
            k += 1
        used.add(n)
        return n

    b.bodies[0].name = unique(_safe(b.bodies[0].name))
    for body in b.bodies[1:]:
        jt = body.joint
        if jt.kind == "planar":
            rot = [m for m in body.members if b.m.elements[m].dim == 3]
            body.name = unique(_safe(rot[0].rpartition(".")[0]) if rot else "base_link")
            jt.name = unique("planar_base")
            continue
        cands = outputs.get(jt.integrator or "", [])
        top = [c for c in cands if "." not in c]
        jname = (top or cands or [None])[0]
        prefix = jt.element.name.rpartition(".")[0]
        jt.name = unique(_safe(jname or prefix or jt.element.name))
        rot = [m for m in body.members if b.m.elements[m].dim == 3] or body.members
        link = rot[0].rpartition(".")[0] if rot else ""
        body.name = unique(_safe(link) if link else jt.name + "_link")


def _gravity(b: _Builder, angles: dict | None = None, wrenches: dict | None = None):
    """Gravity in the base frame, when every body's forces are m g (else None).

    ``angles`` (body -> joint angle) and ``wrenches`` (body -> the forces' wrench)
    give another configuration than q = 0.
    """
    gs = []
    Rw = {0: np.eye(3)}
    for k, body in enumerate(b.bodies):
        if k:
            Rw[k] = Rw[body.parent] @ body.R
            if angles is not None and body.joint.kind == "continuous":
                Rw[k] = Rw[k] @ _rot(body.joint.axis, angles[k])
        if body.joint is not None and body.joint.kind == "wheel":
            continue     # a wheel's weight does no work on the plane: the model has none
        wrench = body.wrench if wrenches is None else wrenches[k]
        inert = _inertial(body)
        if inert is None:
            if np.abs(wrench).max() > 0:
                return None
            continue
        m, c, _ = inert
        g_body = wrench[3:] / m
        scale = m * np.abs(g_body).max() * max(np.abs(c).max(), 1e-6)
        if np.abs(wrench[:3] - m * np.cross(c, g_body)).max() > 1e-9 * scale + 1e-300:
            return None     # a torque that is not the weight's
        gs.append(Rw[k] @ g_body)
    if not gs:
        return None
    g = gs[0]
    for x in gs[1:]:
        if np.abs(x - g).max() > 1e-9 * max(1.0, np.abs(g).max()):
            return None
    return g


# ------------------------------------------------------------------ writing
def _rpy(R) -> tuple[float, float, float]:
    """Roll, pitch, yaw with R = Rz(yaw) Ry(pitch) Rx(roll) (the URDF convention).

    Yaw and pitch from the first column; roll from what is left,
    Ry(pitch)^T Rz(yaw)^T R = Rx(roll), which stays exact near pitch = +-90 deg.
    """
    R = np.asarray(R, float)
    yaw = math.atan2(R[1, 0], R[0, 0]) if abs(R[1, 0]) + abs(R[0, 0]) > 0 else 0.0
    pitch = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    cy, sy, cp, s_p = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, s_p], [0.0, 1.0, 0.0], [-s_p, 0.0, cp]])
    rest = ry.T @ rz.T @ R
    roll = math.atan2(rest[2, 1], rest[1, 1])
    return roll, pitch, yaw


def _f(x: float) -> str:
    x = float(x)
    if abs(x) < 1e-300:
        x = 0.0
    text = repr(x)     # the shortest text that reads back as the same double
    return text[:-2] if text.endswith(".0") else text


def _v(xs) -> str:
    xs = [float(x) for x in xs]
    big = max([abs(x) for x in xs] + [0.0])
    return " ".join(_f(0.0 if abs(x) < 1e-15 * big else x) for x in xs)


def _inertial(body: UrdfBody):
    """Mass, COM and inertia about the COM from the 6x6 spatial inertia about the origin."""
    S = (body.inertia + body.inertia.T) / 2
    m = np.trace(S[3:, 3:]) / 3
    if np.abs(S).max() == 0:
        return None
    if m <= 0 or np.abs(S[3:, 3:] - m * np.eye(3)).max() > 1e-9 * m:
        _fail(f"the masses of body '{body.name}' do not make one rigid body (translational "
              "inertia is not m*I)")
    # ww = Jc + m skew(c)^T skew(c); wv = m skew(c)^T
    c = _unskew(S[:3, 3:] / m)
    J = S[:3, :3] - m * _skew(c).T @ _skew(c)
    J = (J + J.T) / 2
    J[np.abs(J) < 1e-15 * np.abs(J).max()] = 0.0
    return m, c, J


def render_urdf(tree: UrdfTree, source: str = "") -> str:
    bodies = tree.bodies
    lines = ['<?xml version="1.0"?>',
             f"<!-- written by bondgraph export-urdf{(' from ' + source) if source else ''} -->",
             "<!-- joints are 'continuous': revolute joints without limits (the model has none) -->"]
    g = tree.gravity
    root_rot = None
    if g is None:
        lines.append("<!-- gravity: none found (see the warnings, if any) -->")
    elif np.linalg.norm(g) == 0:
        lines.append("<!-- gravity: none in the model -->")
    else:
        gn = np.linalg.norm(g)
        lines.append(f"<!-- gravity: {_f(gn)} m/s^2 along -z of the world frame "
                     f"(in the base frame: {_v(g)}) -->")
        u = -g / gn
        if np.abs(u - np.array([0.0, 0.0, 1.0])).max() > 1e-12:
            # the turn taking u (up, base frame) to z (world)
            z = np.array([0.0, 0.0, 1.0])
            ax = np.cross(u, z)
            s, co = np.linalg.norm(ax), float(u @ z)
            root_rot = (_rot(ax / s, math.atan2(s, co)) if s > 1e-12 else
                        _rot(np.array([1.0, 0.0, 0.0]), math.pi))
    for note in tree.skipped:
        lines.append(f"<!-- not exported: {note} -->")
    for note in tree.warnings:
        lines.append(f"<!-- warning: {note} -->")
    lines.append(f"<robot name={quoteattr(_safe(tree.name))}>")
    if root_rot is not None:
        names = {b.name for b in bodies} | {b.joint.name for b in bodies if b.joint is not None}
        world = next(w for w in ("world", "world_frame", "world_frame_0") if w not in names)
        lines.append(f"  <link name={quoteattr(world)}/>")
        lines.append(f"  <joint name={quoteattr(world + '_to_' + bodies[0].name)} type=\"fixed\">")
        lines.append(f"    <parent link={quoteattr(world)}/>")
        lines.append(f"    <child link={quoteattr(bodies[0].name)}/>")
        lines.append(f'    <origin xyz="0 0 0" rpy="{_v(_rpy(root_rot))}"/>')
        lines.append("  </joint>")
    for body in bodies:
        inert = _inertial(body)
        if inert is None:
            lines.append(f"  <link name={quoteattr(body.name)}/>")
            continue
        m, c, J = inert
        lines.append(f"  <link name={quoteattr(body.name)}>")
        lines.append("    <inertial>")
        lines.append(f'      <origin xyz="{_v(c)}" rpy="0 0 0"/>')
        lines.append(f'      <mass value="{_f(m)}"/>')
        lines.append(f'      <inertia ixx="{_f(J[0, 0])}" ixy="{_f(J[0, 1])}" ixz="{_f(J[0, 2])}" '
                     f'iyy="{_f(J[1, 1])}" iyz="{_f(J[1, 2])}" izz="{_f(J[2, 2])}"/>')
        lines.append("    </inertial>")
        lines.append("  </link>")
    leaders = {body.joint.leader: body.joint for body in bodies[1:] if body.joint.leads}
    for body in bodies[1:]:
        jt = body.joint
        kind = "planar" if jt.kind == "planar" else "continuous"
        if jt.kind == "planar":
            lines.append("  <!-- the mobile base: a planar joint (x, y, yaw) of the world frame, which is "
                         "the base frame at q = 0; its wheels roll without slipping, a "
                         "nonholonomic constraint that URDF cannot state: impose it in the "
                         "simulator -->")
        if jt.kind == "wheel":
            lines.append(f"  <!-- wheel of radius {_f(body.rolling)} m rolling without slipping; "
                         "the model has its spin inertia and its mass only -->")
        lines.append(f'  <joint name={quoteattr(jt.name)} type="{kind}">')
        lines.append(f"    <parent link={quoteattr(bodies[body.parent].name)}/>")
        lines.append(f"    <child link={quoteattr(body.name)}/>")
        lines.append(f'    <origin xyz="{_v(body.p)}" rpy="{_v(_rpy(body.R))}"/>')
        lines.append(f'    <axis xyz="{_v(jt.axis)}"/>')
        lead = leaders.get(jt.leader)
        if lead is not jt:
            if lead is None:
                _fail(f"joint '{jt.name}' follows a joint rate that no exported joint carries",
                      jt.element)
            lines.append(f"    <mimic joint={quoteattr(lead.name)} multiplier=\"{_f(jt.multiplier)}\" "
                         'offset="0"/>')
        lines.append("  </joint>")
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def export_urdf(model: Model, source: str = "") -> str:
    """The URDF text of ``model``'s kinematic and inertial tree."""
    return render_urdf(urdf_tree(_as_model(model)), source)


def write_urdf(model: Model, path, *, inputs=(), source: str = "") -> list:
    """Write the URDF atomically (:mod:`bondgraph.fileio`), never over an input;
    returns the warnings (also written as comments)."""
    from ..fileio import write_text

    tree = urdf_tree(_as_model(model))
    write_text(path, render_urdf(tree, source), inputs=inputs, option="-o")
    return list(tree.warnings)
