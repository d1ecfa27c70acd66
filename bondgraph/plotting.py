"""Plots of simulation results (matplotlib).

Stage: takes a :class:`~bondgraph.simulate.SimulationResult` and returns a
:class:`matplotlib.figure.Figure` (optionally saved to PNG, SVG or PDF).
Computation lives in :mod:`bondgraph.simulate`; this module only draws.

Signals are grouped into subplots that share the time axis: by unit when
the result knows the units (``result.info["units"]``, a ``{name: unit}``
mapping), with the elements of a vector signal (``x[0]``, ``x[1]``, ...)
always kept together; without units every signal (or vector) gets its own
subplot, and beyond :data:`MAX_SUBPLOTS` groups everything shares one axes.
"""
from __future__ import annotations

import os
import re
import sys
from pathlib import Path
from typing import Sequence

__all__ = ["plot_result", "plot_tracking", "MAX_SUBPLOTS", "SAVE_FORMATS"]

#: more groups than this are drawn on a single shared axes
MAX_SUBPLOTS = 6
#: file suffixes :func:`plot_result` can write
SAVE_FORMATS = (".png", ".svg", ".pdf")

_INDEXED = re.compile(r"^(.*)\[(\d+)\]$")
#: height of one legend row at fontsize x-small, the space a panel keeps free of legend rows,
#: and the width of one legend column beside the axes [inches]
LEGEND_ROW_IN = 0.145
LEGEND_MARGIN_IN = 0.45
LEGEND_COLUMN_IN = 2.2


def _figure(n_rows: int, interactive: bool):
    """A figure with ``n_rows`` stacked axes; pyplot only for interactive use."""
    if interactive:
        import matplotlib

        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
                or os.environ.get("MPLBACKEND") or "matplotlib.pyplot" in sys.modules):
            matplotlib.use("Agg")  # headless: no GUI backend to try
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(n_rows, 1, sharex=True, squeeze=False,
                                 figsize=(8, 1.2 + 2.2 * n_rows))
    else:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        fig = Figure(figsize=(8, 1.2 + 2.2 * n_rows))
        FigureCanvasAgg(fig)
        axes = fig.subplots(n_rows, 1, sharex=True, squeeze=False)
    return fig, [row[0] for row in axes]


def _groups(names: Sequence[str], units: dict) -> list[tuple[str | None, list[str]]]:
    """Ordered (unit, names) groups."""
    def base(n: str) -> str:
        m = _INDEXED.match(n)
        return m.group(1) if m else n

    groups: dict = {}
    order: list = []
    for n in names:
        u = units.get(n) or units.get(base(n))
        key = ("unit", u) if units and u else ("name", base(n))
        if key not in groups:
            groups[key] = []
            order.append(key)
        groups[key].append(n)
    return [(k[1] if k[0] == "unit" else (units.get(k[1]) if units else None), groups[k]) for k in order]


def _default_names(result) -> list[str]:
    """The model's own (top-level) outputs, names without a dot, when it declares
    any; else every output (those of its library components, ``motor.i``); else
    the states.  A component's outputs often repeat the model's own (the DC motor
    drive's ``i`` is ``motor.i``), and a big model has hundreds of them."""
    outputs = list(result.output_names)
    top = [n for n in outputs if "." not in n]
    return top or outputs or list(result.state_names) or [n for n in result.names]


def plot_result(result, names: Sequence[str] | None = None, path=None, title: str | None = None):
    """Plot signals of a simulation result against time.

    Parameters
    ----------
    result : SimulationResult
    names : sequence of str, optional
        Signals to plot; default: the model's own top-level outputs (names
        without a dot), or, when it declares none, the outputs of its library
        components, or the states when there are no outputs at all.
    path : str or Path, optional
        Save the figure there; the suffix (``.png``, ``.svg``, ``.pdf``)
        picks the format.
    title : str, optional
        Figure title.

    Returns
    -------
    matplotlib.figure.Figure
    """
    from .errors import SimulationError

    if names is None:
        names = _default_names(result)
    names = list(names)
    missing = [n for n in names if n not in result]
    if missing:
        raise SimulationError(f"cannot plot {', '.join(missing)}: no such signal "
                              f"(have: {', '.join(result.names)})")
    if path is not None:
        suffix = Path(path).suffix.lower()
        if suffix not in SAVE_FORMATS:
            raise SimulationError(f"cannot save a plot as '{suffix or path}' (use {', '.join(SAVE_FORMATS)})")
    units = dict(result.info.get("units", {}) or {})
    groups = _groups(names, units) if names else [(None, [])]
    shared = len(groups) > MAX_SUBPLOTS
    if shared:
        groups = [(None, names)]
    fig, axes = _figure(len(groups), interactive=path is None)
    longest = max((len(m) for _, m in groups), default=0)
    rows = 20  # legend rows per column beside the axes
    if longest > 8:  # room for the legends beside the axes, in as many columns as their panels' height needs
        height = fig.get_size_inches()[1] + 0.12 * min(longest, 20)
        rows = max(4, int((height / len(groups) - LEGEND_MARGIN_IN) / LEGEND_ROW_IN))
        fig.set_size_inches(8 + LEGEND_COLUMN_IN * -(-longest // rows), height)
    t = result.time
    for ax, (unit, members) in zip(axes, groups):
        for n in members:
            u = units.get(n)
            label = n if shared or not u or u == unit else f"{n} [{u}]"
            if shared and u:
                label = f"{n} [{u}]"
            ax.plot(t, result[n], label=label, linewidth=1.4)
        if unit and not shared:
            ax.set_ylabel(f"[{unit}]")
        elif len(members) == 1:
            ax.set_ylabel(members[0])
        ax.grid(True, alpha=0.3)
        if len(members) > 1 or unit or shared:
            if len(members) > 8:  # many signals: a legend beside the axes, in columns
                ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="x-small", frameon=False,
                          ncol=-(-len(members) // rows))
            else:
                ax.legend(loc="best", fontsize="small", frameon=False)
    axes[-1].set_xlabel("time [s]")
    if len(t):
        axes[-1].set_xlim(t[0], t[-1])
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    if path is not None:
        from .fileio import save_figure

        save_figure(fig, path)  # atomic: a temporary file renamed into place
    return fig


def plot_tracking(result, torques, n: int, path=None, title: str | None = None, torque_time=None):
    """Joint trajectories and torques side by side (the layout of thesis Figs 3.25 and 3.40).

    ``result`` holds outputs ``q1..qn``; ``torques`` is an (m, n) array sampled
    at ``torque_time`` (default: the result's time points).
    """
    import numpy as np

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4))
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2)
    t = result.time
    torques = np.asarray(torques)
    tt = t if torque_time is None else np.asarray(torque_time)
    for i in range(n):
        ax1.plot(t, result[f"q{i + 1}"], label=f"q{i + 1}")
        ax2.plot(tt, torques[:, i] * 1e3, label=f"tau{i + 1}")
    ax1.set(xlabel="time [s]", ylabel="joint angle [rad]", title="joint trajectories")
    ax2.set(xlabel="time [s]", ylabel="torque [mN·m]", title="joint torques")
    for ax in (ax1, ax2):
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize="small", frameon=False)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    if path is not None:
        from .fileio import save_figure

        save_figure(fig, path)  # atomic: a temporary file renamed into place
    return fig
