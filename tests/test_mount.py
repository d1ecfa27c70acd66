"""library/mount.bg (Mount): a rigid constant transform from a parent body frame to a child
frame, w' = R^T w, v' = R^T (v + w x p) (thesis (3.118)-(3.119); the schema of
data/robot.json's mounts), with all four ports 1-junctions (common flow).

References and tolerances:

* an arm (a random 3-joint MDHChain whose first row has alpha = a = 0) carried by a moving
  random 2-joint chain through a Mount Rx(alpha_m) Tx(a_m) Rz(theta_m) Tz(d_m) equals the
  single MDHChain of the concatenated table with the mount folded into the arm's first row
  (alpha_m, a_m, theta_m + theta_1, d_m + d_1): accelerations at random states and torques
  and the final state of a random-torque run, 1e-12 relative; and both agree with the
  Lagrange reference (bondgraph.reference.lagrange) of that table (q'', M, G), 1e-9;
* a Mount with a general rotation and offset on a fixed base: the reference's
  base_transform [R p; 0 1], 1e-9 relative (q'', M, G);
* two chains on one Mount, and on one PalmMount (on a moving chain): the Lagrange
  reference of the tree (both folded first rows with the carrier's last joint as parent),
  1e-9 relative, with exactly one state pair per joint (nothing spurious);
* a Mount on a Mount equals one Mount with the composed transform (R1 R2, p1 + R1 p2),
  1e-12 relative;
* PalmMount (hand.bg) is a Mount: it carries a chain on a moving body like Mount, 1e-12.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bondgraph import SolverOptions, compile_model, crosscheck, load_model, simulate
from bondgraph.crosscheck import ChainMap
from bondgraph.reference import LagrangeModel, random_chain

TOL = 1e-9
EXACT = 1e-12


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0], [0, 0, 1]])


# the mount transform: Rx(alpha) Tx(a) Rz(theta) Tz(d), an MDH row
AM, A_M, TH_M, D_M = 0.9, 0.13, -0.6, 0.07
R_M = _rx(AM) @ _rz(TH_M)
P_M = _rx(AM) @ np.array([A_M, 0.0, D_M])


def _tables(seed_lower, seed_arm, n_lower=2, n_arm=3):
    lower = random_chain(n_lower, seed_lower)
    lower["tip"] = {"alpha": 0.0, "a": 0.0, "d": 0.0}       # the carrier's tip frame = its frame n
    arm = random_chain(n_arm, seed_arm)
    arm["joints"][0].update(alpha=0.0, a=0.0)                 # Rz(theta) Tz(d) commutes with Tz(d_m)
    return lower, arm


def _folded(row):
    return dict(row, alpha=AM, a=A_M, theta_offset=row["theta_offset"] + TH_M, d=row["d"] + D_M)


def _serial(lower, arm):
    joints = lower["joints"] + [_folded(arm["joints"][0])] + arm["joints"][1:]
    return dict(arm, joints=[dict(j, parent=k - 1) for k, j in enumerate(joints)])


def _acts(chains):
    """Inputs tau1.., Se sources and outputs q/w numbered along [(instance, n), ...]."""
    lines, k = [], 0
    for inst, n in chains:
        for i in range(1, n + 1):
            k += 1
            lines.append(f"    input tau{k} = 0; Se a{k} = tau{k}; a{k} -> {inst}.joint[{i}].drive")
            lines.append(f"    output q{k} = {inst}.q[{i}]; output w{k} = {inst}.w[{i}]")
    return "\n".join(lines)


def _write(tmp_path, name, tables, body):
    for key, table in tables.items():
        (tmp_path / f"{key}.json").write_text(json.dumps(table))
    (tmp_path / "mount.json").write_text(json.dumps({"R": R_M.tolist(), "p": P_M.tolist()}))
    path = tmp_path / f"{name}.bg"
    path.write_text(body)
    return compile_model(load_model(path))


def _mounted(tmp_path, lower, arm, mount="Mount mnt(R = T.R, p = T.p)"):
    n1, n2 = len(lower["joints"]), len(arm["joints"])
    return _write(tmp_path, "mounted", {"lower": lower, "arm": arm}, f"""
import mdh_chain
import mount
import hand
model Mounted {{
    data A = "lower.json"
    data B = "arm.json"
    data T = "mount.json"
    FixedBase base
    MDHChain lower(F = A)
    {mount}
    MDHChain arm(F = B, R_base = lower.R0[{n1}] * T.R)
    FreeEnd tip
    base.w -> lower.base_w; base.v -> lower.base_v
    lower.tip_w -> mnt.{'parent_w' if 'PalmMount' not in mount else 'palm_w'}
    lower.tip_v -> mnt.{'parent_v' if 'PalmMount' not in mount else 'palm_v'}
    mnt.w -> arm.base_w; mnt.v -> arm.base_v
    arm.tip_w -> tip.w; arm.tip_v -> tip.v
{_acts([("lower", n1), ("arm", n2)])}
}}
""")


def _single(tmp_path, table):
    return _write(tmp_path, "single", {"full": table}, f"""
import mdh_chain
model Single {{
    data F = "full.json"
    FixedBase base
    MDHChain arm(F = F)
    FreeEnd tip
    base.w -> arm.base_w; base.v -> arm.base_v
    arm.tip_w -> tip.w; arm.tip_v -> tip.v
{_acts([("arm", len(table["joints"]))])}
}}
""")


def _compare(sys_a, sys_b, n, seed, n_points=50):
    """Worst relative difference of q'' between two chain models at random states/torques."""
    ca, cb = ChainMap(sys_a, n, "numpy"), ChainMap(sys_b, n, "numpy")
    rng = np.random.default_rng(seed)
    worst = 0.0
    for _ in range(n_points):
        q, qd, tau = rng.uniform(-np.pi, np.pi, n), rng.uniform(-2, 2, n), rng.uniform(-5, 5, n)
        a, b = ca.qdd(q, qd, tau), cb.qdd(q, qd, tau)
        worst = max(worst, np.max(np.abs(a - b)) / np.max(np.abs(b)))
    return worst


def _final_state(system, n, seed, stop=0.3):
    rng = np.random.default_rng(seed)
    amp, w = rng.uniform(-2, 2, n), rng.uniform(1, 5, n)
    inputs = {f"tau{i + 1}": f"{float(amp[i])!r} * sin({float(w[i])!r} * t)" for i in range(n)}
    res = simulate(system, stop, step=stop, inputs=inputs,
                   options=SolverOptions("DOP853", 1e-13, 1e-15), backend="numpy")
    return np.array([res[f"{k}{i + 1}"][-1] for k in "qw" for i in range(n)])


@pytest.fixture(scope="module")
def folded(tmp_path_factory):
    """The carrier + arm tables, their folded serial table and its single-chain model."""
    tmp = tmp_path_factory.mktemp("folded")
    lower, arm = _tables(11, 21)
    full = _serial(lower, arm)
    return tmp, lower, arm, full, _single(tmp, full)


def test_mounted_arm_equals_the_folded_single_chain(folded):
    tmp, lower, arm, full, single = folded
    mounted = _mounted(tmp, lower, arm)
    assert len(mounted.state_names) == len(single.state_names) == 10
    assert _compare(mounted, single, 5, 1) <= EXACT
    xa, xb = _final_state(mounted, 5, 1), _final_state(single, 5, 1)
    assert np.max(np.abs(xb)) > 0.1
    assert np.max(np.abs(xa - xb)) <= EXACT * np.max(np.abs(xb)), np.max(np.abs(xa - xb))
    fig = crosscheck.pointwise(mounted, LagrangeModel.from_dict(full), n_points=50, seed=1)
    assert fig["qdd_rel"] < TOL and fig["mass_matrix_rel"] < TOL and fig["gravity_rel"] < TOL, fig


def test_the_mount_matters(folded):
    # the check can fail: the arm bonded straight to the carrier's tip (no Mount) is another robot
    tmp, lower, arm, full, single = folded
    bare = _write(tmp, "bare", {"lower": lower, "arm": arm}, f"""
import mdh_chain
model Bare {{
    data A = "lower.json"
    data B = "arm.json"
    FixedBase base
    MDHChain lower(F = A)
    MDHChain arm(F = B, R_base = lower.R0[2])
    FreeEnd tip
    base.w -> lower.base_w; base.v -> lower.base_v
    lower.tip_w -> arm.base_w; lower.tip_v -> arm.base_v
    arm.tip_w -> tip.w; arm.tip_v -> tip.v
{_acts([("lower", 2), ("arm", 3)])}
}}
""")
    assert _compare(bare, single, 5, 0, n_points=10) > 1e-2


def test_palm_mount_is_a_mount(folded):
    tmp, lower, arm, full, single = folded
    palm = _mounted(tmp, lower, arm, mount="PalmMount mnt(R = T.R, p = T.p)")
    assert len(palm.state_names) == 10
    assert _compare(palm, single, 5, 7, n_points=30) <= EXACT


def test_mount_with_a_general_transform_on_a_fixed_base(tmp_path):
    rng = np.random.default_rng(4)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.linalg.det(q))                      # a proper rotation, not an MDH row
    p = rng.uniform(-0.3, 0.3, 3)
    arm = random_chain(3, 31)
    (tmp_path / "g.json").write_text(json.dumps({"R": R.tolist(), "p": p.tolist()}))
    system = _write(tmp_path, "general", {"arm": arm}, f"""
import mdh_chain
import mount
model General {{
    data B = "arm.json"
    data G = "g.json"
    FixedBase base
    Mount mnt(R = G.R, p = G.p)
    MDHChain arm(F = B, R_base = G.R)
    FreeEnd tip
    base.w -> mnt.parent_w; base.v -> mnt.parent_v
    mnt.w -> arm.base_w; mnt.v -> arm.base_v
    arm.tip_w -> tip.w; arm.tip_v -> tip.v
{_acts([("arm", 3)])}
}}
""")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    fig = crosscheck.pointwise(system, LagrangeModel.from_dict(dict(arm, base_transform=T.tolist())),
                               n_points=50, seed=4)
    assert fig["qdd_rel"] < TOL and fig["mass_matrix_rel"] < TOL and fig["gravity_rel"] < TOL, fig


@pytest.mark.parametrize("kind", ["Mount", "PalmMount"])
def test_two_chains_on_one_mount(tmp_path, kind):
    # PalmMount (hand.bg) is a Mount: before, its child ports were 0-junctions, where a second
    # chain's velocity was added to the first's (extra states, another model)
    parent = "parent" if kind == "Mount" else "palm"
    lower, left = _tables(41, 42, n_arm=3)
    _, right = _tables(41, 43, n_arm=2)
    system = _write(tmp_path, "two", {"lower": lower, "left": left, "right": right}, f"""
import mdh_chain
import mount
import hand
model Two {{
    data A = "lower.json"
    data L = "left.json"
    data Rt = "right.json"
    data T = "mount.json"
    FixedBase base
    MDHChain lower(F = A)
    {kind} mnt(R = T.R, p = T.p)
    MDHChain left(F = L, R_base = lower.R0[2] * T.R)
    MDHChain right(F = Rt, R_base = lower.R0[2] * T.R)
    FreeEnd tl
    FreeEnd tr
    base.w -> lower.base_w; base.v -> lower.base_v
    lower.tip_w -> mnt.{parent}_w; lower.tip_v -> mnt.{parent}_v
    mnt.w -> left.base_w; mnt.v -> left.base_v
    mnt.w -> right.base_w; mnt.v -> right.base_v
    left.tip_w -> tl.w; left.tip_v -> tl.v
    right.tip_w -> tr.w; right.tip_v -> tr.v
{_acts([("lower", 2), ("left", 3), ("right", 2)])}
}}
""")
    assert len(system.state_names) == 14                    # q and one rate per joint, no more
    # the tree: joints 0-1 serial; left 2-4 on joint 1 (first row folded); right 5-6 on joint 1
    joints = (lower["joints"]
              + [dict(_folded(left["joints"][0]), parent=1)]
              + [dict(j, parent=2 + k) for k, j in enumerate(left["joints"][1:])]
              + [dict(_folded(right["joints"][0]), parent=1)]
              + [dict(right["joints"][1], parent=5)])
    tree = dict(lower, joints=joints)
    tree.pop("tip")
    fig = crosscheck.pointwise(system, LagrangeModel.from_dict(tree), n_points=50, seed=5)
    assert fig["qdd_rel"] < TOL and fig["mass_matrix_rel"] < TOL and fig["gravity_rel"] < TOL, fig


def test_a_mount_on_a_mount_composes(tmp_path):
    lower, arm = _tables(51, 52)
    rng = np.random.default_rng(6)
    q1, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q2, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R1, R2 = q1 * np.sign(np.linalg.det(q1)), q2 * np.sign(np.linalg.det(q2))
    p1, p2 = rng.uniform(-0.2, 0.2, 3), rng.uniform(-0.2, 0.2, 3)
    mounts = {"m1": (R1, p1), "m2": (R2, p2), "m12": (R1 @ R2, p1 + R1 @ p2)}
    for key, (R, p) in mounts.items():
        (tmp_path / f"{key}.json").write_text(json.dumps({"R": R.tolist(), "p": p.tolist()}))

    def build(name, chain):
        return _write(tmp_path, name, {"lower": lower, "arm": arm}, f"""
import mdh_chain
import mount
model {name} {{
    data A = "lower.json"
    data B = "arm.json"
    data M1 = "m1.json"
    data M2 = "m2.json"
    data M12 = "m12.json"
    FixedBase base
    MDHChain lower(F = A)
    FreeEnd tip
    base.w -> lower.base_w; base.v -> lower.base_v
{chain}
    arm.tip_w -> tip.w; arm.tip_v -> tip.v
{_acts([("lower", 2), ("arm", 3)])}
}}
""")
    two = build("TwoMounts", """
    Mount m1(R = M1.R, p = M1.p)
    Mount m2(R = M2.R, p = M2.p)
    MDHChain arm(F = B, R_base = lower.R0[2] * M12.R)
    lower.tip_w -> m1.parent_w; lower.tip_v -> m1.parent_v
    m1.w -> m2.parent_w; m1.v -> m2.parent_v
    m2.w -> arm.base_w; m2.v -> arm.base_v""")
    one = build("OneMount", """
    Mount m(R = M12.R, p = M12.p)
    MDHChain arm(F = B, R_base = lower.R0[2] * M12.R)
    lower.tip_w -> m.parent_w; lower.tip_v -> m.parent_v
    m.w -> arm.base_w; m.v -> arm.base_v""")
    assert _compare(two, one, 5, 6, n_points=30) <= EXACT

