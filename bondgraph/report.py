"""Human- and machine-readable reports of an equation system.

Stage: takes an :class:`~bondgraph.equations.EquationSystem` and returns text
(:func:`equations_text`), LaTeX (:func:`equations_latex`) or a JSON-ready
``dict`` (:func:`equations_json`).  Nothing is computed here: the report
lists what :func:`~bondgraph.equations.derive_equations` produced — states,
inputs, parameters, the causal equations in program order (assignments and
algebraic blocks), outputs and notes.

An algebraic block whose tear variables include state derivatives
``der(x)`` is the implicit form ``M(x)·der(x) = f`` (derivative causality or
Karnopp generalised velocities); the report says so explicitly.
"""
from __future__ import annotations

import math
import re
from typing import Any

import sympy as sp

__all__ = ["equations_text", "equations_latex", "equations_json", "summary", "value_unit",
           "derived_input_description"]

IMPLICIT_NOTE = "implicit form M(x)·der(x) = f"


# ------------------------------------------------------------------ helpers
def value_unit(unit: str | None) -> str | None:
    """The unit that a variable's numbers are in, for the unit the system carries.

    The elaborator gives every variable the unit its numbers are in, so the unit
    is shown as it is: an output declared ``[mm/s]`` has its value in mm/s (the
    expression is divided by 1e-3), and a parameter, input or integrator declared
    with a factor other than 1 (``[mH]``, ``[mm]``) carries the SI name of its
    dimension (``H``, ``m``), because its number is SI.  Kept as the one place
    where the equations, LaTeX and FMU reports read a unit.
    """
    if not unit:
        return unit
    return str(unit).strip()


def _derived_inputs(system) -> dict:
    """``der(u)`` -> ``u`` for the derived inputs of ``system`` (none for an older system)."""
    return dict(getattr(system, "derived_inputs", None) or {})


def _split_inputs(system) -> tuple[list, list]:
    """``system.inputs`` as (the model's own inputs, the derived inputs ``der(u)``)."""
    derived = _derived_inputs(system)
    own = [i for i in system.inputs if i[0] not in derived]
    return own, [i for i in system.inputs if i[0] in derived]


def derived_input_description(system, name: str) -> str:
    """What the derived input ``name`` (``der(u)``) is: the time derivative of
    the model input ``u``, which the simulator supplies (no value is given
    for it), and the derivative-causal element that needs it."""
    base = _derived_inputs(system)[name]
    text = f"time derivative of input {base}, supplied by the simulator"
    origin = (getattr(system, "derived_input_origins", None) or {}).get(name)
    element = system.element_of(origin) if origin and hasattr(system, "element_of") else None
    if element is not None:
        text += f" (needed by {element.kind} {element.name})"
    elif origin:
        text += f" (needed by {origin})"
    return text


def _number(v: Any) -> Any:
    """A JSON-friendly number, or the expression as a string."""
    if isinstance(v, sp.Basic):
        if v.is_number:
            try:
                return float(v)
            except TypeError:
                return str(v)
        return str(v)
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    return f


def _fmt_number(v: Any) -> str:
    n = _number(v)
    if isinstance(n, float):
        if math.isfinite(n) and n == int(n) and abs(n) < 1e15:
            return str(int(n))
        return f"{n:.6g}"
    return str(n)


def _s(expr) -> str:
    """Short sympy text: ``1.0`` rather than ``1.00000000000000``."""
    return sp.sstr(expr, full_prec=False)


def _is_der(sym: sp.Symbol) -> bool:
    return sym.name.startswith("der(")


def _target_name(sym: sp.Symbol) -> str:
    return sym.name


def _block_is_implicit(block) -> bool:
    return any(_is_der(v) for v in block.tears)


def _steps(system) -> list[dict]:
    """The program as plain dicts (shared by the three formats)."""
    out = []
    for st in system.program:
        if hasattr(st, "symbol"):
            out.append({"type": "assign", "target": st.symbol, "expr": st.expr, "origin": st.origin})
        else:
            out.append({
                "type": "block",
                "size": st.size,
                "linear": bool(st.linear),
                "implicit": _block_is_implicit(st),
                "tears": list(st.tears),
                "inner": [{"target": a.symbol, "expr": a.expr, "origin": a.origin} for a in st.inner],
                "residuals": list(st.residuals),
                "origins": list(st.origins),
            })
    return out


def summary(system) -> dict:
    """Counts and structural facts used by ``bondgraph check``.

    Returns a dict with ``states``, ``inputs`` (the model's own inputs),
    ``parameters``, ``outputs`` (counts), ``input_names``, ``derived_inputs``
    (the names ``der(u)`` of the input derivatives that derivative causality
    needs; the simulator computes them, they are not inputs), ``derivative_causality`` (element names), ``virtual`` (names
    of generalised velocities/efforts), ``algebraic_loops`` (list of
    ``(size, linear, implicit, origins)``) and ``explicit`` (bool).
    """
    cg = system.causal_graph
    loops = [(b.size, bool(b.linear), _block_is_implicit(b), list(b.origins)) for b in system.blocks]
    own, derived = _split_inputs(system)
    return {
        "name": system.name,
        "states": len(system.states),
        "inputs": len(own),  # the model's own inputs; der(u) are in "derived_inputs"
        "input_names": [i[0] for i in own],
        "derived_inputs": [i[0] for i in derived],
        "parameters": len(system.parameters),
        "outputs": len(system.outputs),
        "elements": len(system.model.elements),
        "bonds": len(system.model.bonds),
        "derivative_causality": [e.name for e in cg.derivative],
        "virtual": [v.element.name for v in cg.virtual],
        "algebraic_loops": loops,
        "explicit": bool(system.is_explicit),
    }


def _form_line(system) -> str:
    n = len(system.states)
    if system.is_explicit:
        return f"explicit ODE der(x) = f(x, u, t) with {n} state{'s' if n != 1 else ''}"
    return f"{IMPLICIT_NOTE} with {n} state{'s' if n != 1 else ''} (M solved at every step)"


# --------------------------------------------------------------------- text
def equations_text(system) -> str:
    """The equations of ``system`` as plain text.

    Sections: header, states (initial value and kind), inputs, parameters,
    equations in program order, outputs, notes.
    """
    lines: list[str] = [f"model {system.name}", f"  {_form_line(system)}", ""]

    def unit(u):
        u = value_unit(u)
        return f" [{u}]" if u else ""

    lines.append(f"states ({len(system.states)}):")
    w = max((len(s.name) for s in system.states), default=0)
    for s in system.states:
        where = f" of {s.element}" if s.element and s.element != s.name else ""
        lines.append(f"  {s.name.ljust(w)}  initial {_fmt_number(s.initial)}{unit(s.unit)}  ({s.kind}{where})")
    if not system.states:
        lines.append("  (none)")
    lines.append("")
    own, derived = _split_inputs(system)
    lines.append(f"inputs ({len(own)}):")
    for name, _sym, default, u in own:
        lines.append(f"  {name}{unit(u)}  default {_fmt_number(default)}")
    if not own:
        lines.append("  (none)")
    lines.append("")
    if derived:
        lines.append(f"derived inputs ({len(derived)}):")
        for name, _sym, _default, u in derived:
            lines.append(f"  {name}{unit(u)}: {derived_input_description(system, name)}")
        lines.append("")
    lines.append(f"parameters ({len(system.parameters)}):")
    for name, _sym, value, u in system.parameters:
        lines.append(f"  {name} = {_fmt_number(value)}{unit(u)}")
    if not system.parameters:
        lines.append("  (none)")
    lines.append("")
    cg = system.causal_graph
    if cg.derivative:
        lines.append("derivative causality: " + ", ".join(f"{e.kind}:{e.name}" for e in cg.derivative))
    if cg.virtual:
        lines.append("generalised velocities/efforts (Karnopp): " + ", ".join(v.element.name for v in cg.virtual))
    if cg.derivative or cg.virtual:
        lines.append("")
    lines.append("equations (causal order):")
    steps = _steps(system)
    width = max((len(s["target"].name) for s in steps if s["type"] == "assign"), default=0)
    width = min(width, 32)
    for s in steps:
        if s["type"] == "assign":
            lhs = _target_name(s["target"]).ljust(width)
            origin = f"    # {s['origin']}" if s["origin"] else ""
            lines.append(f"  {lhs} = {_s(s['expr'])}{origin}")
            continue
        kind = "linear" if s["linear"] else "nonlinear, solved by Newton"
        head = f"  algebraic loop of size {s['size']} ({kind})"
        if s["implicit"]:
            head += f": {IMPLICIT_NOTE}"
        lines.append(head + ":")
        lines.append("    tears: " + ", ".join(v.name for v in s["tears"]))
        for a in s["inner"]:
            origin = f"    # {a['origin']}" if a["origin"] else ""
            lines.append(f"    {a['target'].name} = {_s(a['expr'])}{origin}")
        for r in s["residuals"]:
            lines.append(f"    0 = {_s(r)}")
        if s["origins"]:
            lines.append("    from: " + ", ".join(s["origins"]))
    lines.append("")
    lines.append(f"outputs ({len(system.outputs)}):")
    for name, expr, u in system.outputs:
        lines.append(f"  {name}{unit(u)} = {_s(expr)}")
    if not system.outputs:
        lines.append("  (none)")
    if system.notes:
        lines.append("")
        lines.append("notes:")
        for n in system.notes:
            lines.append(f"  - {n}")
    return "\n".join(lines) + "\n"


# -------------------------------------------------------------------- LaTeX
_INDEX = re.compile(r"^(.*)\[(\d+)\]$")


def _tex_escape(s: str) -> str:
    return s.replace("\\", r"\backslash ").replace("_", r"\_").replace("#", r"\#").replace("%", r"\%") \
        .replace("&", r"\&").replace("$", r"\$").replace("{", r"\{").replace("}", r"\}")


_TEX_UNIT_CHARS = {"\u03a9": r"\Omega", "\u00b5": r"\mu ", "\u03bc": r"\mu ", "\u00b0": r"^{\circ}"}
_UNIT_FACTOR = re.compile(r"([^*/^.]+)(?:\^(-?\d+))?")


def _tex_unit(unit: str) -> str:
    """LaTeX of a unit as written (``N*m/A`` -> ``\\mathrm{N}\\cdot\\mathrm{m}/\\mathrm{A}``,
    ``kg*m^2`` -> ``\\mathrm{kg}\\cdot\\mathrm{m}^{2}``); text it cannot split is set upright."""
    out, pos = [], 0
    while pos < len(unit):
        m = _UNIT_FACTOR.match(unit, pos)
        if not m:
            return r"\mathrm{" + _tex_escape(unit) + "}"
        text = m.group(1)
        text = text[:-3] + "\u03a9" if text.lower().endswith("ohm") else text
        name = "".join(_TEX_UNIT_CHARS.get(ch, _tex_escape(ch)) for ch in text)
        out.append(r"\mathrm{" + name + "}" + (f"^{{{m.group(2)}}}" if m.group(2) else ""))
        pos = m.end()
        if pos < len(unit):
            if unit[pos] not in "*./":
                return r"\mathrm{" + _tex_escape(unit) + "}"
            out.append("/" if unit[pos] == "/" else r"\cdot ")
            pos += 1
    return "".join(out)


def _latex_name(name: str) -> str:
    """LaTeX for a program variable name such as ``L1.p``, ``der(C1.q)``, ``b3.e[1]``."""
    for prefix, macro in (("der(", r"\dot"), ("dot(", r"\dot")):
        if name.startswith(prefix) and name.endswith(")"):
            return macro + "{" + _latex_name(name[len(prefix):-1]) + "}"
    if name.startswith("out:"):
        return r"y_{\mathrm{" + _tex_escape(name[4:]) + "}}"
    idx = None
    m = _INDEX.match(name)
    if m:
        name, idx = m.group(1), m.group(2)
    if "." in name:
        path, var = name.rsplit(".", 1)
        var_tex = sp.latex(sp.Symbol(var)) if var.isidentifier() else r"\mathrm{" + _tex_escape(var) + "}"
        sub = r"\mathrm{" + _tex_escape(path) + "}"
        if idx is not None:
            sub += "," + idx
        return f"{{{var_tex}}}_{{{sub}}}"
    base = sp.latex(sp.Symbol(name)) if name.isidentifier() else r"\mathrm{" + _tex_escape(name) + "}"
    if idx is not None:
        return f"{{{base}}}_{{{idx}}}"
    return base


def _symbol_names(system) -> dict:
    names: dict = {}
    exprs: list = []
    for s in _steps(system):
        if s["type"] == "assign":
            exprs += [s["target"], s["expr"]]
        else:
            exprs += list(s["tears"]) + list(s["residuals"])
            for a in s["inner"]:
                exprs += [a["target"], a["expr"]]
    exprs += [e for _n, e, _u in system.outputs]
    exprs += [sym for _n, sym, *_ in system.inputs] + [sym for _n, sym, *_ in system.parameters]
    exprs += [s.symbol for s in system.states]
    for e in exprs:
        for sym in sp.sympify(e).free_symbols:
            if isinstance(sym, sp.Symbol) and sym not in names:
                names[sym] = _latex_name(sym.name)
    return names


def equations_latex(system, standalone: bool = False) -> str:
    """The equations of ``system`` as LaTeX (``align*`` environments).

    Parameters
    ----------
    standalone : bool
        Wrap the result in a complete ``article`` document.
    """
    names = _symbol_names(system)

    def tex(e) -> str:
        return sp.latex(sp.sympify(e), symbol_names=names)

    def unit(u):
        u = value_unit(u)
        return rf"\ [{_tex_unit(u)}]" if u else ""

    out: list[str] = [f"% equations of model {system.name}: {_form_line(system)}"]
    out.append(r"\paragraph{States}")
    if system.states:
        out.append(r"\begin{align*}")
        rows = [rf"{tex(s.symbol)}(0) &= {tex(sp.sympify(s.initial))}{unit(s.unit)}"
                rf" && \text{{{_tex_escape(s.kind)}}}" for s in system.states]
        out.append(" \\\\\n".join(rows))
        out.append(r"\end{align*}")
    else:
        out.append("none")
    own, derived = _split_inputs(system)
    if own:
        out.append(r"\paragraph{Inputs} $" + ", ".join(tex(sym) + unit(u) for _n, sym, _d, u in own) + "$")
    if derived:
        out.append(r"\paragraph{Derived inputs}")
        out.append(r"\begin{itemize}")
        out.extend(rf"\item ${tex(sym)}{unit(u)}$: {_tex_escape(derived_input_description(system, n))}"
                   for n, sym, _d, u in derived)
        out.append(r"\end{itemize}")
    if system.parameters:
        out.append(r"\paragraph{Parameters}")
        out.append(r"\begin{align*}")
        out.append(" \\\\\n".join(rf"{tex(sym)} &= {tex(sp.Float(v) if not float(v).is_integer() else sp.Integer(int(v)))}"
                                  f"{unit(u)}" for _n, sym, v, u in system.parameters))
        out.append(r"\end{align*}")
    out.append(r"\paragraph{Equations} (causal order)")
    rows: list[str] = []

    def flush():
        if rows:
            out.append(r"\begin{align*}")
            out.append(" \\\\\n".join(rows))
            out.append(r"\end{align*}")
            rows.clear()

    for s in _steps(system):
        if s["type"] == "assign":
            rows.append(f"{tex(s['target'])} &= {tex(s['expr'])}")
            continue
        flush()
        kind = "linear" if s["linear"] else "nonlinear (Newton)"
        text = f"Algebraic loop of size {s['size']}, {kind}"
        if s["implicit"]:
            text += r", implicit form $M(x)\,\dot{x} = f$"
        out.append(r"\noindent " + text + ". Tears: $" + ", ".join(tex(v) for v in s["tears"]) + "$.")
        for a in s["inner"]:
            rows.append(f"{tex(a['target'])} &= {tex(a['expr'])}")
        for r in s["residuals"]:
            rows.append(f"0 &= {tex(r)}")
        flush()
    flush()
    if system.outputs:
        out.append(r"\paragraph{Outputs}")
        out.append(r"\begin{align*}")
        out.append(" \\\\\n".join(rf"{_latex_name('out:' + n)} &= {tex(e)}{unit(u)}" for n, e, u in system.outputs))
        out.append(r"\end{align*}")
    if system.notes:
        out.append(r"\paragraph{Notes}")
        out.append(r"\begin{itemize}")
        out += [r"\item " + _tex_escape(n) for n in system.notes]
        out.append(r"\end{itemize}")
    body = "\n".join(out) + "\n"
    if standalone:
        return ("\\documentclass{article}\n\\usepackage{amsmath}\n\\begin{document}\n"
                f"\\section*{{Model {_tex_escape(system.name)}}}\n{body}\\end{{document}}\n")
    return body


# --------------------------------------------------------------------- JSON
def _json_input(system, name, default, unit) -> dict:
    base = _derived_inputs(system).get(name)
    entry = {"name": name, "default": _number(default), "unit": unit, "derived": base is not None}
    if base is not None:
        entry["derivative_of"] = base
        entry["description"] = derived_input_description(system, name)
    return entry


def equations_json(system) -> dict:
    """The equations of ``system`` as a JSON-serialisable ``dict``.

    Expressions are sympy strings (``str(expr)``).  Keys: ``name``, ``form``
    (``"explicit"`` or ``"implicit"``), ``states``, ``inputs`` (each with
    ``"derived"``; a derived input ``der(u)`` also has ``"derivative_of"``
    and ``"description"``),
    ``parameters``, ``equations`` (program order; each ``{"type": "assign",
    "target", "expr", "origin"}`` or ``{"type": "block", "size", "linear",
    "implicit", "tears", "inner", "residuals", "origins"}``), ``outputs``,
    ``derivative_causality``, ``virtual``, ``notes``.
    """
    eqs = []
    for s in _steps(system):
        if s["type"] == "assign":
            eqs.append({"type": "assign", "target": s["target"].name, "expr": str(s["expr"]),
                        "origin": s["origin"]})
        else:
            eqs.append({
                "type": "block", "size": s["size"], "linear": s["linear"], "implicit": s["implicit"],
                "tears": [v.name for v in s["tears"]],
                "inner": [{"target": a["target"].name, "expr": str(a["expr"]), "origin": a["origin"]}
                          for a in s["inner"]],
                "residuals": [str(r) for r in s["residuals"]],
                "origins": s["origins"],
            })
    cg = system.causal_graph
    return {
        "name": system.name,
        "form": "explicit" if system.is_explicit else "implicit",
        "states": [{"name": s.name, "initial": _number(s.initial), "kind": s.kind, "element": s.element,
                    "unit": s.unit, "derivative": s.derivative.name} for s in system.states],
        "inputs": [_json_input(system, n, d, u) for n, _s, d, u in system.inputs],
        "parameters": [{"name": n, "value": _number(v), "unit": u} for n, _s, v, u in system.parameters],
        "equations": eqs,
        "outputs": [{"name": n, "expr": str(e), "unit": u} for n, e, u in system.outputs],
        "derivative_causality": [e.name for e in cg.derivative],
        "virtual": [v.element.name for v in cg.virtual],
        "notes": list(system.notes),
    }
