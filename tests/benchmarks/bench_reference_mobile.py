"""CPU cost of the mobile-manipulator reference (bondgraph/reference/mobile.py), issue 11.

    OPENBLAS_NUM_THREADS=1 python tests/benchmarks/bench_reference_mobile.py

Prints, for the 18-DOF robot and the 56-DOF assistant, the process CPU time of
one forward_dynamics, one reduced_mass_matrix and one reduced_bias (the mean over
random states), and of a 0.1 s zero-torque ``simulate`` (DOP853, rtol 1e-10).
"""
from __future__ import annotations

import time

import numpy as np

from bondgraph.reference.mobile import MobileManipulator


def per_call(fn, args, repeat=3):
    best = np.inf
    for _ in range(repeat):
        t0 = time.process_time()
        for a in args:
            fn(*a)
        best = min(best, (time.process_time() - t0) / len(args))
    return best


def main() -> None:
    for label, cfg in (("18 DOF", {}), ("56 DOF", {"hands": True, "head": True})):
        robot = MobileManipulator.from_robot(**cfg)
        rng = np.random.default_rng(0)
        p, m = robot.n_coordinates, robot.n_velocities
        states = [(rng.uniform(-np.pi, np.pi, p), rng.uniform(-2, 2, m), rng.uniform(-5, 5, m))
                  for _ in range(20)]
        robot.forward_dynamics(*states[0])
        fd = per_call(robot.forward_dynamics, states)
        mb = per_call(robot.reduced_mass_matrix, [(q,) for q, _, _ in states])
        rb = per_call(robot.reduced_bias, [(q, z) for q, z, _ in states])
        t0 = time.process_time()
        res = robot.simulate((0.0, 0.1), states[0][0], 0.1 * states[0][1], rtol=1e-10, atol=1e-12)
        sim = time.process_time() - t0
        print(f"{label}: forward_dynamics {fd * 1e3:.1f} ms, reduced_mass_matrix {mb * 1e3:.1f} ms, "
              f"reduced_bias {rb * 1e3:.1f} ms; simulate 0.1 s: {sim:.1f} s CPU, "
              f"{res.solution.nfev} evaluations")


if __name__ == "__main__":
    main()
