"""CPU cost of the Fig 3.41 cross-check (bondgraph/robot_crosscheck.py), issue 11.

    OPENBLAS_NUM_THREADS=1 python tests/benchmarks/bench_robot_crosscheck.py [ROBOT ...]

For each robot (default: upper_body and mobile_manipulator; also
mobile_manipulator_hands, assistant) prints the process CPU time of the 10 s
closed loop (computed torque (3.106), LSODA rtol 1e-12), its controller calls
and error, and of the open loop over the 2 s horizon (DOP853), after building
the model (not timed).
"""
from __future__ import annotations

import sys
import time

from bondgraph import compile_model, load_model
from bondgraph import robot_crosscheck as rc
from bondgraph.resources import robots_dir


def main(names) -> None:
    for name in names:
        spec = rc.ROBOTS[name]
        ref = rc.load_reference(spec)
        rmap = rc.RobotMap(compile_model(load_model(robots_dir() / spec.file)), ref)
        traj = rc.Fig341Trajectory(ref)
        t0 = time.process_time()
        cl = rc.closed_loop(rmap, traj, 10.0)
        cpu_cl = time.process_time() - t0
        t0 = time.process_time()
        ol = rc.open_loop(rmap, traj, 2.0)
        cpu_ol = time.process_time() - t0
        print(f"{name} ({len(ref.input_names)} DOF): closed loop 10 s {cpu_cl:.1f} s CPU "
              f"({cl['controller_calls']} controller calls, {cl['result'].info['nfev']} RHS, "
              f"max |q - q_d| {cl['error']:.1e}); open loop 2 s {cpu_ol:.1f} s CPU incl. the torque "
              f"fit (max |q - q_d| {ol['error']:.1e})", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:] or ["upper_body", "mobile_manipulator"])
