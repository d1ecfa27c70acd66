"""Free fall of the 56-DOF robot (robots/assistant.bg): where DOP853 spends its steps.

Run:  python tests/benchmarks/bench_freefall.py [--stop S] [--rtol R] [--atol A]

The C backend's derivatives (``compile_backend(system, "c")``) of the model
with every input 0 (gravity on, from rest, as bench_fmu's case ``zero``) are
integrated with scipy's DOP853 (the same Dormand-Prince 8(5,3) pair as the
FMU's ``_solver`` 2).  The error norm of every trial step is recorded per
state (the 5th-order error estimate err5_i / scale_i), so the state that
dominates the estimate and the step size are known at every step.  Printed:

* accepted / rejected steps, evaluations, the step size per time window and
  the states that dominate the error estimate (counted over all trial steps);
* max |w| per joint group (waist, arms, fingers, head) per window (the wheel
  column is nan: the wheel states are momenta; the wheel rates are printed
  with the energy, from the reference's omega_r, omega_l);
* the eigenvalues of the finite-difference Jacobian of the derivatives at rest
  and at the time of the smallest accepted step: the largest |Im|, the most
  negative Re, and the joints of the fastest mode.
* the total energy (independent Lagrange reference) at 11 times, the finger
  part of the kinetic energy, and the C accelerations against the reference's
  at the fastest state;
* ``--finger-damping C``: an experiment, tau = -C w on the finger torque inputs.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def group_of(name: str) -> str:
    if ".base." in name:
        return "wheels/base"
    if "ub.body.joint[" in name:
        k = int(name.split("ub.body.joint[")[1].split("]")[0])
        return "waist" if k <= 2 else ("right arm" if k <= 9 else "left arm")
    if ".rh." in name or ".lh." in name:
        return "fingers"
    if name.startswith("head."):
        return "head"
    return "other"


def jacobian(f, t, x):
    f0 = f(t, x)
    J = np.empty((len(x), len(x)))
    for k in range(len(x)):
        h = 1e-7 * max(1.0, abs(x[k]))
        xp = x.copy()
        xp[k] += h
        J[:, k] = (f(t, xp) - f0) / h
    return J


def spectrum(label, f, t, x, names):
    J = jacobian(f, t, x)
    ev, V = np.linalg.eig(J)
    k = int(np.argmax(np.abs(ev)))
    kre = int(np.argmin(ev.real))
    v = np.abs(V[:, k])
    top = np.argsort(v)[::-1][:4]
    print(f"  {label}: max |lambda| {abs(ev[k]):.4g} (lambda = {ev[k].real:.3g}{ev[k].imag:+.4g}i), "
          f"max |Im| {np.max(np.abs(ev.imag)):.4g} rad/s ({np.max(np.abs(ev.imag)) / 2 / np.pi:.4g} Hz), "
          f"min Re {ev[kre].real:.4g}, max Re {np.max(ev.real):.4g}")
    print("    fastest mode's largest components: " + ", ".join(f"{names[i]} ({v[i]:.2f})" for i in top))
    mags = np.sort(np.abs(ev))[::-1]
    print("    10 largest |lambda|: " + " ".join(f"{m:.4g}" for m in mags[:10]))
    return ev


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--stop", type=float, default=1.0)
    ap.add_argument("--rtol", type=float, default=1e-8)
    ap.add_argument("--atol", type=float, default=1e-10)
    ap.add_argument("--windows", type=int, default=10)
    ap.add_argument("--finger-damping", type=float, default=0.0,
                    help="experiment: finger joint torques tau = -c w through the inputs [N*m*s/rad] (0: none)")
    args = ap.parse_args()

    from scipy.integrate import DOP853, solve_ivp

    from bondgraph import compile_model, load_model
    from bondgraph.simulate import compile_backend

    print(f"# free fall of robots/assistant.bg, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
          f"{platform.platform()}, {os.cpu_count()} CPUs, load average "
          + " ".join(f"{v:.1f}" for v in os.getloadavg()))
    t0 = time.time()
    system = compile_model(load_model(ROOT / "robots" / "assistant.bg"))
    model = compile_backend(system, "c")
    print(f"model: {len(system.state_names)} states, backend {model.backend}, {time.time() - t0:.0f} s to load")
    names = list(system.state_names)
    p = np.array([system.parameter_values(None)[n] for n in system.parameter_names], dtype=float)
    u = np.zeros(len(system.input_names))
    x0 = np.asarray(system.initial_state(None, None), dtype=float)
    nev = [0]

    # experiment only (the model is unchanged): viscous finger joints through the torque inputs
    damp = []
    if args.finger_damping:
        for h in ("rh", "lh"):
            for k, c in enumerate("timr", start=1):
                for i in range(1, 5):
                    damp.append((system.input_names.index(f"tau_{h}_{c}{i}"),
                                 names.index(f"mh.{h}.finger[{k}].chain.joint[{i}].joint.v")))
        print(f"experiment: finger joint damping c = {args.finger_damping:g} N*m*s/rad on {len(damp)} inputs")

    def f(t, x):
        nev[0] += 1
        for iu, ix in damp:
            u[iu] = -args.finger_damping * x[ix]
        return np.asarray(model.derivatives(t, x, u, p), dtype=float)

    trials = []  # (t, h, norm, argmax state, share of the top state in sum err5^2)

    class Logged(DOP853):
        def _estimate_error_norm(self, K, h, scale):
            err5 = np.dot(K.T, self.E5) / scale
            e2 = err5 ** 2
            k = int(np.argmax(e2))
            norm = super()._estimate_error_norm(K, h, scale)
            trials.append((self.t, h, norm, k, float(e2[k] / max(e2.sum(), 1e-300))))
            return norm

    vel = [i for i, n in enumerate(names) if n.endswith(".v") or n.endswith(".p")]
    t1 = time.time()
    sol = solve_ivp(f, (0.0, args.stop), x0, method=Logged, rtol=args.rtol, atol=args.atol, dense_output=True)
    wall = time.time() - t1
    acc = [r for r in trials if r[2] < 1]
    rej = [r for r in trials if r[2] >= 1]
    print(f"DOP853 rtol {args.rtol:g} atol {args.atol:g}, {args.stop:g} s: {sol.status=}, {len(sol.t) - 1} accepted, "
          f"{len(rej)} rejected, {sol.nfev} evaluations, {wall:.1f} s wall")
    # windows
    edges = np.linspace(0, args.stop, args.windows + 1)
    groups = ["wheels/base", "waist", "right arm", "left arm", "fingers", "head"]
    ts = np.array(sol.t)
    hs = np.diff(ts)
    print("\nwindow [s] | accepted | median h | min h | states dominating err5 (share of trials) | "
          + " | ".join(f"max|w| {g}" for g in groups))
    for a, b in zip(edges[:-1], edges[1:]):
        sel = (ts[:-1] >= a) & (ts[:-1] < b)
        tr = [r for r in trials if a <= r[0] < b]
        dom = {}
        for r in tr:
            dom[names[r[3]]] = dom.get(names[r[3]], 0) + 1
        top = sorted(dom.items(), key=lambda kv: -kv[1])[:3]
        tt = np.linspace(a, b, 200)
        X = sol.sol(tt)
        wmax = []
        for g in groups:
            idx = [i for i in vel if group_of(names[i]) == g and not names[i].endswith("Iw.p")]  # wheels: below
            wmax.append(np.max(np.abs(X[idx])) if idx else float("nan"))
        print(f"{a:.2f}-{b:.2f} | {sel.sum()} | {np.median(hs[sel]) if sel.any() else float('nan'):.3g} | "
              f"{np.min(hs[sel]) if sel.any() else float('nan'):.3g} | "
              + ", ".join(f"{n.replace('.chain.joint', '.j').replace('.joint.v', '')} {c / max(len(tr), 1):.0%}"
                          for n, c in top)
              + " | " + " | ".join(f"{w:.3g}" for w in wmax))
    # per-state: max |w| of the fastest joints
    X = sol.sol(np.linspace(0, args.stop, 2000))
    order = sorted(vel, key=lambda i: -np.max(np.abs(X[i])))[:8]
    print("\nfastest joint rates (max |v| over the run): "
          + ", ".join(f"{names[i]} {np.max(np.abs(X[i])):.3g}" for i in order))
    fq = [i for i, n in enumerate(names) if group_of(n) == "fingers" and n.endswith(".q")]
    print(f"finger joint angles at t = {args.stop:g}: max |q| {np.max(np.abs(sol.y[fq, -1])):.4g} rad "
          f"({np.max(np.abs(sol.y[fq, -1])) / 2 / np.pi:.1f} turns); thesis Table 2.4 range: -90..120 deg")
    # step size against the fastest finger rate: the rotation per step
    fv = [i for i in vel if group_of(names[i]) == "fingers"]
    wf = np.max(np.abs(sol.y[fv, :-1]), axis=0)
    late = ts[:-1] >= 1.75
    for lab, sel in (("t < 1.25 s", ts[:-1] < 1.25), ("t >= 1.75 s", late)):
        if sel.any():
            print(f"h * max|finger rate| over accepted steps, {lab}: median {np.median(hs[sel] * wf[sel]):.3g} rad, "
                  f"90th percentile {np.percentile(hs[sel] * wf[sel], 90):.3g} rad ({sel.sum()} steps)")
    arm = sorted([i for i in vel if "arm" in group_of(names[i])], key=lambda i: -np.max(np.abs(X[i])))[:4]
    print("fastest arm joints (ub.body.joint[3..9] right, [10..16] left): "
          + ", ".join(f"{names[i]} {np.max(np.abs(X[i])):.3g}" for i in arm))
    # dominance overall
    dom = {}
    for r in trials:
        g = group_of(names[r[3]])
        dom[g] = dom.get(g, 0) + 1
    print("error-estimate dominating group over all trials: "
          + ", ".join(f"{g} {c / len(trials):.0%}" for g, c in sorted(dom.items(), key=lambda kv: -kv[1])))
    # spectrum
    print("\nlinearised spectrum (finite-difference Jacobian of the C derivatives):")
    spectrum("t = 0 (rest)", f, 0.0, x0, names)
    k = int(np.argmin(hs))
    spectrum(f"t = {ts[k]:.3f} (smallest accepted step h = {hs[k]:.3g})", f, ts[k], sol.y[:, k], names)
    kw = int(np.argmax(np.max(np.abs(sol.y[vel]), axis=0)))
    spectrum(f"t = {ts[kw]:.3f} (largest joint rate)", f, ts[kw], sol.y[:, kw], names)
    kend = len(ts) - 1
    spectrum(f"t = {ts[kend]:.3f} (end)", f, ts[kend], sol.y[:, kend], names)

    # energy (the independent Lagrange reference of bondgraph.robot_crosscheck) and a pointwise
    # check of the C derivatives against the reference's forward dynamics at the fastest state
    from bondgraph.robot_crosscheck import ROBOTS, RobotMap, load_reference

    ref = load_reference(ROBOTS["assistant"])
    rm = RobotMap(system, ref, "c")
    fing = np.array([("_rh_" in n or "_lh_" in n) for n in rm.velocity_names])
    print("\nenergy along the DOP853 run (reference total_energy; finger KE = 1/2 zf^T M_ff zf with the "
          "other rates set to 0):")
    E0 = None
    wh = [i for i, n in enumerate(rm.velocity_names) if "omega" in n or "wheel" in n]
    for t in np.linspace(0, args.stop, 11):
        q, z = rm.read(rm._y(sol.sol(t)))
        E = ref.total_energy(q, z)
        E0 = E if E0 is None else E0
        zf = np.where(fing, z, 0.0)
        kf = ref.total_energy(q, zf) - ref.total_energy(q, 0 * z)
        kin = E - ref.total_energy(q, 0 * z)
        print(f"  t = {t:.2f}: E - E0 = {E - E0:.3e} J, kinetic {kin:.4g} J, finger-only kinetic {kf:.4g} J, "
              f"max |finger rate| {np.max(np.abs(z[fing])):.4g} rad/s, wheel rates "
              + " ".join(f"{z[i]:.3g}" for i in wh) + " rad/s")
    q, z = rm.read(rm._y(sol.y[:, kw]))
    a_c = rm.zeta_dot(q, z, np.zeros(len(ref.input_names)))
    a_r = np.asarray(ref.forward_dynamics(q, z, np.zeros(len(ref.input_names))), dtype=float)
    print(f"  pointwise at t = {ts[kw]:.3f}: max |zeta' C - reference| = {np.max(np.abs(a_c - a_r)):.3g} "
          f"(max |zeta'| {np.max(np.abs(a_r)):.3g})")


if __name__ == "__main__":
    main()
