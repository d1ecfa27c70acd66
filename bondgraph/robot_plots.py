"""Figures of the robot cross-check (matplotlib): thesis Fig 3.41 and the error curves.

Takes a run of :mod:`bondgraph.robot_crosscheck` (the dict returned by
``open_loop`` / ``closed_loop``: ``result``, ``q_d``, ``tau``) with its
:class:`~bondgraph.robot_crosscheck.RobotMap`, and returns a
:class:`matplotlib.figure.Figure` (optionally saved, atomically, to PNG, SVG
or PDF).  Computation lives in :mod:`bondgraph.robot_crosscheck`.
"""
from __future__ import annotations

import numpy as np

__all__ = ["plot_fig341", "plot_reference_model_error", "plot_errors", "GROUPS"]

#: panel groups by coordinate-name prefix (Fig 3.41 a-c; d is the platform posture)
GROUPS = (("waist", ("q_w",)), ("right arm", ("q_r",)), ("left arm", ("q_l",)))


def _new_figure(rows: int, cols: int, size):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size)
    FigureCanvasAgg(fig)
    return fig, np.atleast_2d(fig.subplots(rows, cols, squeeze=False))


def _save(fig, path):
    if path is not None:
        from .fileio import save_figure

        save_figure(fig, path)
    return fig


def _members(names, prefixes, exclude=("q_rh_", "q_lh_")):
    return [k for k, n in enumerate(names)
            if any(n.startswith(p) for p in prefixes) and not any(n.startswith(e) for e in exclude)]


def plot_fig341(run: dict, rmap, path=None, title: str | None = None):
    """The eight panels of thesis Fig 3.41: (a)-(c) waist, right and left arm angles, (d) the
    platform posture, (e)-(h) the torques of the wheels, the waist, the right and the left arm.

    Model (bond graph) solid, desired path dashed.
    """
    res, q_d, tau = run["result"], np.asarray(run["q_d"]), np.asarray(run["tau"])
    t = res.time
    names = rmap.coordinate_names
    q = np.column_stack([res[n] for n in names])
    inputs = list(rmap.ref.input_names)
    fig, ax = _new_figure(4, 2, (12, 13))
    panels = [ax[0, 0], ax[0, 1], ax[1, 0], ax[1, 1], ax[2, 0], ax[2, 1], ax[3, 0], ax[3, 1]]
    for letter, a in zip("abcdefgh", panels):
        a.grid(True, alpha=0.3)
        a.set_xlabel("time [s]")
        a.text(0.01, 0.97, f"({letter})", transform=a.transAxes, va="top", fontweight="bold")
    for a, (label, prefixes) in zip(panels[:3], GROUPS):
        for k in _members(names, prefixes):
            line, = a.plot(t, q[:, k], label=names[k][2:])
            a.plot(t, q_d[:, k], "--", color=line.get_color(), lw=0.8)
        a.set(title=f"joint angles of the {label}", ylabel="angle [rad]")
        a.legend(fontsize="x-small", ncol=2, frameon=False, loc="best")
    a = panels[3]
    if "phi" in names:
        for n, style in (("x_c", "m"), ("y_c", "m"), ("phi", "rad")):
            k = names.index(n)
            line, = a.plot(t, q[:, k], label=f"{n} [{style}]")
            a.plot(t, q_d[:, k], "--", color=line.get_color(), lw=0.8)
        a.set(title="posture of the mobile platform", ylabel="x_c, y_c [m], phi [rad]")
        a.legend(fontsize="x-small", frameon=False, loc="upper left")
    else:
        a.set(title="posture of the mobile platform")
        a.text(0.5, 0.5, "fixed base: no platform", ha="center", transform=a.transAxes)
    tau_groups = (("wheels", ("tau_wheel_",)), ("waist", ("tau_w",)), ("right arm", ("tau_r",)),
                  ("left arm", ("tau_l",)))
    for a, (label, prefixes) in zip(panels[4:], tau_groups):
        ks = [k for k, n in enumerate(inputs) if any(n.startswith(p) for p in prefixes)
              and (label == "wheels" or not n.startswith("tau_wheel_"))
              and not n.startswith(("tau_rh_", "tau_lh_"))]
        for k in ks:
            a.plot(t, tau[:, k], label=inputs[k][4:])
        a.set(title=f"joint torques of the {label}", ylabel="torque [N·m]")
        if ks:
            a.legend(fontsize="x-small", ncol=2, frameon=False, loc="best")
        else:
            a.text(0.5, 0.5, "none", ha="center", transform=a.transAxes)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_reference_model_error(run: dict, rmap, path=None, title: str | None = None):
    """Three axes: the reference (desired) coordinates, the model's, and model - reference."""
    res, q_d = run["result"], np.asarray(run["q_d"])
    t = res.time
    names = rmap.coordinate_names
    q = np.column_stack([res[n] for n in names])
    fig, ax = _new_figure(3, 1, (9, 10))
    a_ref, a_mod, a_err = ax[:, 0]
    for k, n in enumerate(names):
        a_ref.plot(t, q_d[:, k], lw=0.9, label=n)
        a_mod.plot(t, q[:, k], lw=0.9)
        a_err.plot(t, q[:, k] - q_d[:, k], lw=0.9)
    a_ref.set(title="reference: desired path q_d (Lagrange model's coordinates)", ylabel="q_d")
    a_mod.set(title="model: bond-graph robot q", ylabel="q")
    a_err.set(title=f"error q - q_d (max |.| = {np.max(np.abs(q - q_d)):.2e})", ylabel="q - q_d",
              xlabel="time [s]")
    for a in (a_ref, a_mod, a_err):
        a.grid(True, alpha=0.3)
    if len(names) <= 24:
        a_ref.legend(fontsize="xx-small", ncol=4, frameon=False, loc="best")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_errors(runs: dict, rmap, path=None, title: str | None = None):
    """max over coordinates of |q - q_d| against time, one semilog axis per run (name -> run)."""
    fig, ax = _new_figure(len(runs), 1, (8, 2.8 * len(runs) + 0.6))
    for a, (label, run) in zip(ax[:, 0], runs.items()):
        e = np.maximum(np.asarray(run["error_t"]), 1e-17)
        a.semilogy(run["result"].time, e)
        a.set(title=f"{label}: max |q - q_d| = {run['error']:.2e}", ylabel="|q - q_d|", xlabel="time [s]")
        a.grid(True, which="both", alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)
