"""Causality assignment (SCAP) with exact handling of dependent storage.

Stage: takes a :class:`~bondgraph.model.Model` (the flat graph) and returns a
:class:`CausalGraph`: for every bond, which end sets the effort; for every
storage element whether it is in integral or derivative causality; and the
*generalised velocities* (Karnopp 1977) that were introduced where a
1-junction's flow is set by no bond (dually, generalised efforts at 0-junctions).

Order of the Sequential Causality Assignment Procedure:

1. fixed causality: sources, rectangular transformers/gyrators, non-invertible
   gyrators, bonds the user fixed;
2. bonds with a user preference;
3. storage elements, each tentatively in integral causality; a choice that
   leads to a conflict is undone and the element is left to propagation
   (it ends up in derivative causality);
4. resistors (resistance causality first, conductance if that conflicts);
5. any bond still open (junction loops).

A junction whose bonds all impose its common variable (a 1-junction where
every bond imposes effort) gets a virtual source whose value becomes a state:
its residual equation ``effort = 0`` is Lagrange's equation for that
generalised velocity.  Real conflicts raise :class:`CausalityError` naming the
elements involved.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from .errors import CausalityError, Diagnostic
from .model import Bond, Element, Model

__all__ = ["CausalGraph", "VirtualSource", "assign_causality"]


@dataclass(eq=False)
class VirtualSource:
    """A Karnopp generalised velocity (at a 1-junction) or effort (at a 0-junction)."""

    junction: Element
    kind: str  # "Sf" (generalised velocity at a 1-junction) or "Se"
    element: Element
    bond: Bond


@dataclass
class CausalGraph:
    """The model plus its causality.

    Attributes
    ----------
    model : Model
    effort_setter : dict[Bond, Element]
        For each bond, the element at the end that sets (outputs) the effort.
    derivative : list[Element]
        Storage elements in derivative causality.
    virtual : list[VirtualSource]
        Generalised velocities/efforts that were added.
    """

    model: Model
    effort_setter: dict
    derivative: list
    virtual: list

    def sets_effort(self, bond: Bond, element: Element) -> bool:
        return self.effort_setter[bond] is element

    def causal_stroke(self, bond: Bond) -> Element:
        """The element at the end carrying the causal stroke (the one that receives the effort)."""
        return bond.other(self.effort_setter[bond])

    def integral_causality(self, element: Element) -> bool:
        b = element.bonds[0]
        if element.kind == "C":
            return self.sets_effort(b, element)
        if element.kind == "I":
            return not self.sets_effort(b, element)
        raise ValueError(f"{element.name} is not a storage element")

    def table(self) -> list[tuple[str, str, str]]:
        """(bond, tail, head, effort set by) rows for inspection."""
        rows = []
        for b in self.model.bonds:
            rows.append((b.name, b.tail.element.name, b.head.element.name, self.effort_setter[b].name))
        return rows


class _Conflict(Exception):
    def __init__(self, element: Element, bonds: list[Bond], reason: str):
        self.element = element
        self.bonds = bonds
        self.reason = reason


def _invertible(el: Element) -> bool:
    m = el.value
    if m.shape[0] != m.shape[1]:
        return False
    if el.kind == "GY" and m.shape != (1, 1):
        return bool(el.options.get("invertible", False))
    if m.shape == (1, 1):
        return True
    return el.options.get("invertible", True)


class _Assigner:
    def __init__(self, model: Model):
        self.model = model
        self.setter: dict[Bond, Element] = {}
        self.origin: dict[Bond, Element] = {}
        self.trail: list[Bond] = []
        self.virtual: list[VirtualSource] = []
        self.queue: list[Element] = []
        self.root: Element | None = None
        # Completing a 1-junction whose last open bond would have to set its
        # flow is a choice, not a consequence, once generalised velocities
        # exist: it is deferred until the storage elements have had their say
        # (otherwise a torque source could force a motor's shaft spring into
        # derivative causality that a generalised velocity avoids).
        self.complete = False

    # -- primitive
    def assign(self, bond: Bond, setter: Element) -> None:
        cur = self.setter.get(bond)
        if cur is not None:
            if cur is not setter:
                raise _Conflict(setter, [bond], "conflicting causality on a bond")
            return
        self.setter[bond] = setter
        self.origin[bond] = self.root
        self.trail.append(bond)
        self.queue.append(bond.tail.element)
        self.queue.append(bond.head.element)

    def undo(self, mark: int) -> None:
        while len(self.trail) > mark:
            b = self.trail.pop()
            del self.setter[b]
            self.origin.pop(b, None)

    def propagate(self) -> None:
        while self.queue:
            el = self.queue.pop()
            self.rule(el)

    # -- element rules
    def rule(self, el: Element) -> None:
        k = el.kind
        bonds = el.bonds
        if k in ("Se", "Sf", "C", "I", "R"):
            return
        if k in ("TF", "GY"):
            if len(bonds) < 2:
                return
            b1, b2 = el.ports[0].bond, el.ports[1].bond
            s1 = self.setter.get(b1)
            s2 = self.setter.get(b2)
            if k == "TF":
                # exactly one port has the TF as effort setter
                if s1 is not None and s2 is None:
                    self.assign(b2, b2.other(el) if s1 is el else el)
                elif s2 is not None and s1 is None:
                    self.assign(b1, b1.other(el) if s2 is el else el)
                elif s1 is not None and s2 is not None and (s1 is el) == (s2 is el):
                    raise _Conflict(el, [b1, b2], "a transformer passes effort one way and flow the other")
            else:
                if s1 is not None and s2 is None:
                    self.assign(b2, el if s1 is el else b2.other(el))
                elif s2 is not None and s1 is None:
                    self.assign(b1, el if s2 is el else b1.other(el))
                elif s1 is not None and s2 is not None and (s1 is el) != (s2 is el):
                    raise _Conflict(el, [b1, b2], "a gyrator needs the same causality at both ports")
            return
        # junctions
        strong_in = el.kind == "0"  # 0: exactly one bond imposes effort on the junction
        imposed = []  # bonds whose effort the junction receives (0) / bonds the junction sets effort on (1)
        other = []
        open_ = []
        for b in bonds:
            s = self.setter.get(b)
            if s is None:
                open_.append(b)
            elif (s is not el) == strong_in:
                imposed.append(b)
            else:
                other.append(b)
        if len(imposed) > 1:
            raise _Conflict(el, imposed, "more than one bond imposes the "
                            + ("effort on the 0-junction" if strong_in else "flow on the 1-junction"))
        if len(imposed) == 1:
            for b in open_:
                self.assign(b, el if strong_in else b.other(el))
        elif len(open_) == 1 and (self.complete or strong_in):
            b = open_[0]
            self.assign(b, b.other(el) if strong_in else el)
        elif not open_ and bonds:
            self.add_virtual(el)

    def add_virtual(self, junction: Element) -> None:
        """Every bond leaves the junction's common variable undetermined."""
        kind = "Sf" if junction.kind == "1" else "Se"
        n = sum(1 for v in self.virtual if v.junction is junction)
        name = f"{junction.name}.{'v' if kind == 'Sf' else 'F'}{n or ''}"
        src = Element(name, kind, junction.dim, None, span=junction.span, options={"virtual": True})
        from .model import Port
        src.ports = [Port(src, 0, junction.dim, junction.domain)]
        p = Port(junction, len(junction.ports), junction.dim, junction.domain)
        junction.ports.append(p)
        b = Bond(-1, src.ports[0], p, junction.dim, name)
        src.ports[0].bond = b
        p.bond = b
        self.virtual.append(VirtualSource(junction, kind, src, b))
        self.virtual_bonds.append(b)
        # a virtual Sf sets flow: the junction sets effort on it, and vice versa
        self.assign(b, junction if kind == "Sf" else src)

    # -- phases
    def fixed_requirements(self, el: Element) -> list[tuple[Bond, Element]]:
        k = el.kind
        b = el.bonds
        if k == "Se" and b:
            return [(b[0], el)]
        if k == "Sf" and b:
            return [(b[0], b[0].other(el))]
        if k in ("TF", "GY") and len(b) == 2 and not _invertible(el):
            b1, b2 = el.ports[0].bond, el.ports[1].bond
            # flow in at port 1: the two-port sets the effort at port 1
            if k == "TF":
                return [(b1, el), (b2, b2.other(el))]
            return [(b1, el), (b2, el)]
        if k == "R" and b and el.options.get("causality") in ("resistance", "conductance"):
            return [(b[0], el if el.options["causality"] == "resistance" else b[0].other(el))]
        if k == "C" and el.law is not None and el.value is None and el.inverse_law is None:
            return [(b[0], el)] if b else []  # nonlinear C only in integral causality
        if k == "I" and el.law is not None and el.value is None and el.inverse_law is None:
            return [(b[0], b[0].other(el))] if b else []
        return []

    def try_assign(self, pairs: list[tuple[Bond, Element]], root: Element) -> _Conflict | None:
        mark = len(self.trail)
        vmark = len(self.virtual)
        self.root = root
        try:
            for bond, setter in pairs:
                self.assign(bond, setter)
            self.propagate()
        except _Conflict as c:
            self.queue.clear()
            self.undo(mark)
            self._drop_virtual(vmark)
            return c
        return None

    def _drop_virtual(self, mark: int) -> None:
        while len(self.virtual) > mark:
            v = self.virtual.pop()
            v.junction.ports.remove(v.bond.head)
            self.virtual_bonds.remove(v.bond)

    def force(self, pairs: list[tuple[Bond, Element]], root: Element) -> None:
        self.root = root
        try:
            for bond, setter in pairs:
                self.assign(bond, setter)
            self.propagate()
        except _Conflict as c:
            self.queue.clear()
            raise self.conflict_error(c, root) from None

    def conflict_error(self, c: _Conflict, root: Element) -> CausalityError:
        involved: list[Element] = []
        for b in c.bonds:
            for end in (b.tail.element, b.head.element):
                if end is not c.element and end not in involved:
                    involved.append(end)
            o = self.origin.get(b)
            if o is not None and o not in involved:
                involved.append(o)
        if root is not None and root not in involved:
            involved.append(root)
        names = ", ".join(f"{e.kind} '{e.name}'" for e in involved if e is not c.element)
        what = {"0": "0-junction", "1": "1-junction"}.get(c.element.kind, c.element.kind)
        msg = f"causality conflict at {what} '{c.element.name}': {c.reason}"
        if names:
            msg += f" (involving {names})"
        diags = [Diagnostic(msg, c.element.span, "error", c.element.name)]
        for e in involved:
            if e is not c.element and e.span is not None:
                diags.append(Diagnostic(f"{e.kind} '{e.name}' is involved here", e.span, "note", e.name))
        return CausalityError(diagnostics=diags)

    def run(self) -> CausalGraph:
        m = self.model
        self.virtual_bonds: list[Bond] = []
        els = list(m.elements.values())
        for el in els:  # forget virtual sources of an earlier run
            if el.is_junction:
                el.ports = [p for p in el.ports if p.bond is None or p.bond.index >= 0]
        for el in els:
            if not el.is_junction and len(el.bonds) != len(el.ports):
                missing = len(el.ports) - len(el.bonds)
                raise CausalityError(
                    f"{el.kind} '{el.name}' has {missing} unconnected port{'s' if missing > 1 else ''}",
                    span=el.span, path=el.name)
            if el.is_junction and not el.bonds:
                raise CausalityError(f"junction '{el.name}' has no bonds", span=el.span, path=el.name)
        # 1. fixed: all hard requirements first, then one propagation
        fixed: list[tuple[Bond, Element, Element]] = []
        for el in els:
            fixed += [(b, s, el) for b, s in self.fixed_requirements(el)]
        for b in m.bonds:
            if b.fixed and b.effort_from is not None:
                fixed.append((b, b.effort_from, b.effort_from))
        for b, s, el in fixed:
            self.root = el
            try:
                self.assign(b, s)
            except _Conflict as c:
                raise self.conflict_error(c, el) from None
        self.force([], None)
        # 2. preferences
        for b in m.bonds:
            if not b.fixed and b.effort_from is not None and b not in self.setter:
                self.try_assign([(b, b.effort_from)], b.effort_from)
        # 3. storage, integral preferred
        for el in els:
            if el.kind in ("C", "I") and el.bonds[0] not in self.setter:
                b = el.bonds[0]
                want = el if el.kind == "C" else b.other(el)
                self.try_assign([(b, want)], el)
        # 4. complete the junctions, then resistors
        if getattr(self, "prefer_generalised", False):
            for el in els:
                if el.kind != "1":
                    continue
                open_ = [b for b in el.bonds if b not in self.setter]
                if (len(open_) == 1 and open_[0].other(el).kind == "R"
                        and not any(self.setter.get(b) is el for b in el.bonds)):
                    self.root = el
                    try:
                        self.add_virtual(el)
                        self.propagate()
                    except _Conflict as c:
                        raise self.conflict_error(c, el) from None
        self.complete = True
        self.queue.extend(el for el in els if el.is_junction)
        self.force([], None)
        for el in els:
            if el.kind == "R" and el.bonds[0] not in self.setter:
                b = el.bonds[0]
                first = [(b, el)] if el.value is not None or el.law is not None else [(b, b.other(el))]
                second = [(b, b.other(el))] if first[0][1] is el else [(b, el)]
                if self.try_assign(first, el) is not None:
                    self.force(second, el)
        # 5. whatever is open
        for b in m.bonds:
            if b not in self.setter:
                if self.try_assign([(b, b.tail.element)], b.tail.element) is not None:
                    self.force([(b, b.head.element)], b.head.element)
        # final consistency
        for el in els:
            self.root = el
            try:
                self.rule(el)
                self.propagate()
            except _Conflict as c:
                raise self.conflict_error(c, el) from None
        derivative = [el for el in els if el.kind in ("C", "I") and
                      ((el.kind == "C") != (self.setter[el.bonds[0]] is el))]
        for el in derivative:
            if el.value is None and el.inverse_law is None:
                raise CausalityError(
                    f"{el.kind} '{el.name}' with a nonlinear law ends up in derivative causality; "
                    "give it a linear parameter or change the model", span=el.span, path=el.name)
        for el in els:
            if el.kind == "R":
                b = el.bonds[0]
                if self.setter[b] is el and el.value is None and el.law is None:
                    raise CausalityError(f"R '{el.name}' needs `law` (effort from flow) for resistance causality",
                                         span=el.span, path=el.name)
                if self.setter[b] is not el and el.value is None and el.inverse_law is None:
                    el.options["needs_inversion"] = True
        return CausalGraph(m, dict(self.setter), derivative, list(self.virtual))


def assign_causality(model: Model, *, prefer_generalised: bool = False) -> CausalGraph:
    """Run SCAP on ``model`` and return its :class:`CausalGraph`.

    Parameters
    ----------
    prefer_generalised : bool
        When a 1-junction's flow could only be set by a resistor (every other
        bond imposes effort), give the junction a generalised velocity and the
        resistor resistance causality, instead of putting the resistor in
        conductance causality.  This is what a massless joint with viscous
        friction between rigid bodies needs; :func:`bondgraph.equations.compile_model`
        retries with it when the default choice leads to a higher-index model.

    Raises
    ------
    CausalityError
        On a causality conflict; the message names the elements involved.
    """
    a = _Assigner(model)
    a.prefer_generalised = prefer_generalised
    return a.run()
