"""Code generation from an :class:`~bondgraph.equations.EquationSystem`.

* :mod:`bondgraph.codegen.python` prints the program as plain Python (the
  NumPy backend, no compiler needed);
* :mod:`bondgraph.codegen.c` prints it as C following ``bg_model.h`` (the C
  backend and the FMU export share this code).
"""
from .layout import Layout

__all__ = ["Layout"]
