"""Index layout shared by every backend: where each state, input, parameter and output lives."""
from __future__ import annotations

from dataclasses import dataclass

import sympy as sp

from ..model import t as TIME


@dataclass
class Layout:
    states: list        # sympy symbols, in order
    derivatives: list   # der(x) symbols
    inputs: list
    params: list
    outputs: list       # out:NAME symbols

    @classmethod
    def of(cls, system) -> "Layout":
        return cls(
            [s.symbol for s in system.states],
            [s.derivative for s in system.states],
            [i[1] for i in system.inputs],
            [p[1] for p in system.parameters],
            [sp.Symbol(f"out:{n}", real=True) for n in system.output_names],
        )

    def sources(self) -> dict:
        """symbol -> (array name, index) for the function arguments."""
        src = {TIME: ("t", None)}
        for k, s in enumerate(self.states):
            src[s] = ("x", k)
        for k, s in enumerate(self.inputs):
            src[s] = ("u", k)
        for k, s in enumerate(self.params):
            src[s] = ("p", k)
        return src
