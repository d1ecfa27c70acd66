"""bondgraph: bond-graph models to causal equations, simulations and FMUs.

The pipeline, one module per stage::

    .bg text --lang.parse--> ast.Module --lang.elaborate--> Model
    Model --causality.assign_causality--> CausalGraph
    CausalGraph --equations.derive_equations--> EquationSystem
    EquationSystem --simulate.simulate--> SimulationResult
    EquationSystem --export.fmu--> .fmu

Build a model in code with :class:`Model`, or load a ``.bg`` file with
:func:`load_model`; :func:`compile_model` runs causality and equations.
"""
from __future__ import annotations

import os as _os

# sympy's expression cache (default 1000 entries) thrashes on models with
# thousands of equations, which makes derivation time grow faster than the
# model; a larger cache keeps it linear.  Only effective before sympy loads.
_os.environ.setdefault("SYMPY_CACHE_SIZE", "200000")

from .causality import CausalGraph, assign_causality
from .equations import EquationSystem, compile_model, derive_equations
from .errors import (BgSyntaxError, BondGraphError, CausalityError, Diagnostic, ElaborationError,
                     EquationError, ExportError, SimulationError, SourceSpan)
from .model import Model, t
from .simulate import ClosedLoop, InputTable, SimulationResult, SolverOptions, simulate

__version__ = "0.1.0"

__all__ = [
    "Model",
    "t",
    "assign_causality",
    "CausalGraph",
    "derive_equations",
    "compile_model",
    "EquationSystem",
    "simulate",
    "SimulationResult",
    "SolverOptions",
    "InputTable",
    "ClosedLoop",
    "load_model",
    "BondGraphError",
    "BgSyntaxError",
    "ElaborationError",
    "CausalityError",
    "EquationError",
    "SimulationError",
    "ExportError",
    "Diagnostic",
    "SourceSpan",
    "__version__",
]


def load_model(path, params=None, initial=None, **kw) -> Model:
    """Load a ``.bg`` file (see :func:`bondgraph.lang.load_model`)."""
    from .lang import load_model as _load

    return _load(path, params=params, initial=initial, **kw)
