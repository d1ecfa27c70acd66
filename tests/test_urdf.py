"""bondgraph export-urdf: the URDF against the Lagrange reference, and the CLI.

The URDF is read back with the standard library's XML parser and its mass
matrix M(q) and gravity torques G(q) are computed here, by a small
independent implementation (world-frame Jacobians over the URDF joint tree,
mimic joints folded in), then compared with
:class:`bondgraph.reference.lagrange.LagrangeModel` for the same robot at
random states: |M_urdf - M_ref| <= 1e-9 max|M_ref| and the same for G.
"""
from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import sympy as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bondgraph.cli import main
from bondgraph.errors import ExportError
from bondgraph.export.urdf import export_urdf
from bondgraph.lang import load_model
from bondgraph.reference import FINGER_JSON, LagrangeModel, random_chain

ROOT = Path(__file__).resolve().parents[1]
ROBOTS = ROOT / "robots"
BG = Path(__file__).resolve().parent / "bg"
DATA = ROOT / "library" / "data"
TOL = 1e-9


# ------------------------------------------------- an independent URDF reader
def _rpy(r, p, y):
    cr, sr, cp, s_p, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, s_p], [0, 1, 0], [-s_p, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _axis_angle(u, q):
    u = np.asarray(u, float) / np.linalg.norm(u)
    k = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
    return np.eye(3) + math.sin(q) * k + (1 - math.cos(q)) * k @ k


def _origin(node):
    o = node.find("origin") if node is not None else None
    xyz = [float(x) for x in (o.get("xyz", "0 0 0") if o is not None else "0 0 0").split()]
    rpy = [float(x) for x in (o.get("rpy", "0 0 0") if o is not None else "0 0 0").split()]
    return np.array(xyz), _rpy(*rpy)


class UrdfRobot:
    """Rigid-body tree read from URDF text: M(q) and G(q) by Jacobians."""

    def __init__(self, text: str):
        root = ET.fromstring(text)
        assert root.tag == "robot"
        self.links = {}
        for link in root.findall("link"):
            inert = link.find("inertial")
            if inert is None:
                self.links[link.get("name")] = None
                continue
            c, rc = _origin(inert)
            m = float(inert.find("mass").get("value"))
            a = {k: float(v) for k, v in inert.find("inertia").attrib.items()}
            inertia = np.array([[a["ixx"], a["ixy"], a["ixz"]],
                                [a["ixy"], a["iyy"], a["iyz"]],
                                [a["ixz"], a["iyz"], a["izz"]]])
            self.links[link.get("name")] = (m, c, rc @ inertia @ rc.T)
        self.joints = []
        children = set()
        for j in root.findall("joint"):
            p, r = _origin(j)
            ax = j.find("axis")
            mimic = j.find("mimic")
            self.joints.append({
                "name": j.get("name"), "type": j.get("type"),
                "parent": j.find("parent").get("link"), "child": j.find("child").get("link"),
                "p": p, "R": r,
                "axis": np.array([float(x) for x in ax.get("xyz").split()]) if ax is not None else None,
                "mimic": None if mimic is None else (mimic.get("joint"), float(mimic.get("multiplier", 1)),
                                                     float(mimic.get("offset", 0))),
            })
            children.add(j.find("child").get("link"))
        # a well-formed URDF tree: unique names, known links, one parent per link
        assert len(self.links) == len(root.findall("link"))
        assert len({j["name"] for j in self.joints}) == len(self.joints)
        assert all(j["parent"] in self.links and j["child"] in self.links for j in self.joints)
        assert len(children) == len(self.joints)
        assert all(j["type"] in ("continuous", "revolute", "planar", "fixed") for j in self.joints)
        roots = [n for n in self.links if n not in children]
        assert len(roots) == 1, roots
        self.root = roots[0]
        self.moving = [j["name"] for j in self.joints if j["type"] in ("revolute", "continuous")]
        self.coords = []
        for j in self.joints:
            if j["type"] == "planar":
                self.coords += [j["name"] + ":x", j["name"] + ":y", j["name"] + ":yaw"]
            elif j["type"] in ("revolute", "continuous") and j["mimic"] is None:
                self.coords.append(j["name"])

    def _poses(self, q: dict):
        """World pose of every link and, per moving joint, its Jacobian columns:
        (kind 'R' or 'P', world axis, world point on the axis, rate map)."""
        pose = {self.root: (np.eye(3), np.zeros(3))}
        axes = {}
        pending = list(self.joints)
        while pending:
            for j in list(pending):
                if j["parent"] not in pose:
                    continue
                Rp, pp = pose[j["parent"]]
                R = Rp @ j["R"]
                o = pp + Rp @ j["p"]
                if j["type"] in ("revolute", "continuous"):
                    if j["mimic"] is None:
                        angle, dep = q[j["name"]], {j["name"]: 1.0}
                    else:
                        lead, mult, off = j["mimic"]
                        angle, dep = mult * q[lead] + off, {lead: mult}
                    axes[j["name"]] = [("R", R @ j["axis"] / np.linalg.norm(j["axis"]), o, dep)]
                    R = R @ _axis_angle(j["axis"], angle)
                elif j["type"] == "planar":   # x, y along the joint frame's x, y; yaw about its z
                    assert np.allclose(j["axis"], [0, 0, 1])
                    n = j["name"]
                    o = o + R @ np.array([q[n + ":x"], q[n + ":y"], 0.0])
                    axes[n] = [("P", R[:, 0], None, {n + ":x": 1.0}), ("P", R[:, 1], None, {n + ":y": 1.0}),
                               ("R", R[:, 2], o, {n + ":yaw": 1.0})]
                    R = R @ _axis_angle([0, 0, 1], q[n + ":yaw"])
                else:
                    assert j["type"] == "fixed", j["type"]
                pose[j["child"]] = (R, o)
                pending.remove(j)
        return pose, axes

    def _ancestors(self, link):
        up = {j["child"]: j for j in self.joints}
        out = []
        while link in up:
            out.append(up[link]["name"])
            link = up[link]["parent"]
        return out

    def mass_and_gravity(self, q: dict, g=(0.0, 0.0, -9.81)):
        pose, axes = self._poses(q)
        n = len(self.coords)
        col = {name: k for k, name in enumerate(self.coords)}
        M = np.zeros((n, n))
        G = np.zeros(n)
        for link, inert in self.links.items():
            if inert is None:
                continue
            m, c, inertia = inert
            R, o = pose[link]
            pc = o + R @ c
            Jv = np.zeros((3, n))
            Jw = np.zeros((3, n))
            for name in self._ancestors(link):
                if name not in axes:
                    continue
                for kind, z, oj, dep in axes[name]:
                    for lead, mult in dep.items():
                        if kind == "P":
                            Jv[:, col[lead]] += mult * z
                        else:
                            Jw[:, col[lead]] += mult * z
                            Jv[:, col[lead]] += mult * np.cross(z, pc - oj)
            Iw = R @ inertia @ R.T
            M += m * Jv.T @ Jv + Jw.T @ Iw @ Jw
            G -= m * Jv.T @ np.asarray(g)
        return M, G


def _compare(robot: UrdfRobot, names, ref_M, ref_G, n_points=20, seed=0, q_map=None):
    """Random states: the URDF's M, G (its coordinates ``names``) against the reference."""
    rng = np.random.default_rng(seed)
    assert sorted(robot.coords) == sorted(names)
    worst = 0.0
    for _ in range(n_points):
        q = rng.uniform(-math.pi, math.pi, len(names))
        M, G = robot.mass_and_gravity(dict(zip(names, q)))
        order = [robot.coords.index(x) for x in names]
        M, G = M[np.ix_(order, order)], G[order]
        Mr, Gr = ref_M(q), ref_G(q)
        eM = np.abs(M - Mr).max() / np.abs(Mr).max()
        eG = np.abs(G - Gr).max() / np.abs(Gr).max()
        worst = max(worst, eM, eG)
        assert eM < TOL and eG < TOL, (eM, eG)
    return worst


# ------------------------------------------------------------------- robots
def test_finger_urdf_matches_the_lagrange_reference():
    text = export_urdf(load_model(ROBOTS / "finger.bg"))
    robot = UrdfRobot(text)
    ref = LagrangeModel.from_json(FINGER_JSON)
    names = ["q1", "q2", "q3", "q4"]
    assert robot.root == "palm" and len(robot.moving) == 4
    _compare(robot, names, ref.mass_matrix, ref.gravity, seed=1)


def test_urdf_of_a_model_after_causality_assignment():
    """urdf_tree works on a model that went through assign_causality (which leaves
    virtual bonds of generalised velocities on its junctions), and on the CausalGraph
    and the EquationSystem themselves: the same tree, still matching the reference."""
    from bondgraph.causality import assign_causality
    from bondgraph.equations import derive_equations
    from bondgraph.export.urdf import urdf_tree

    table = random_chain(3, 7)
    model = load_model(BG / "urdf_tree.bg", data={"A": table})
    before = export_urdf(model)
    cg = assign_causality(model)
    assert cg.virtual, "the case needs generalised velocities (virtual bonds on junctions)"
    for obj in (model, cg, derive_equations(cg)):
        assert export_urdf(obj) == before, type(obj).__name__
    assert len(urdf_tree(cg).bodies) == 4  # the base and three links
    ref = LagrangeModel.from_dict(table)
    _compare(UrdfRobot(export_urdf(cg)), [f"tr_q_{i}" for i in range(1, 4)], ref.mass_matrix,
             ref.gravity, seed=6)
    with pytest.raises(ExportError, match="cannot recover a URDF tree from a dict"):
        urdf_tree({})


def _finger_reference(k: int) -> LagrangeModel:
    hand = json.loads((DATA / "hand.json").read_text())
    finger = json.loads(Path(FINGER_JSON).read_text())
    T = np.eye(4)
    T[:3, :3] = hand["fingers"][k]["R"]
    T[:3, 3] = hand["fingers"][k]["p"]
    finger["base_transform"] = T.tolist()
    return LagrangeModel.from_dict(finger)


def test_hand_urdf_matches_five_finger_references_with_the_coupling():
    text = export_urdf(load_model(ROBOTS / "hand.bg"))
    robot = UrdfRobot(text)
    assert len(robot.moving) == 20 and len(robot.coords) == 16
    # the little finger mimics the ring finger, joint by joint, ratio 1
    mimic = {j["name"]: j["mimic"] for j in robot.joints if j["mimic"] is not None}
    assert mimic == {f"q_l{i}": (f"q_r{i}", 1.0, 0.0) for i in range(1, 5)}
    refs = [_finger_reference(k) for k in range(5)]
    names = [f"q_{f}{i}" for f in "timr" for i in range(1, 5)]
    E = np.zeros((20, 16))          # 20 finger joints from the 16 coordinates
    E[:16, :16] = np.eye(16)
    E[16:, 12:16] = np.eye(4)

    def parts(q):
        q20 = E @ q
        M = np.zeros((20, 20))
        G = np.zeros(20)
        for k, ref in enumerate(refs):
            s = slice(4 * k, 4 * k + 4)
            M[s, s] = ref.mass_matrix(q20[s])
            G[s] = ref.gravity(q20[s])
        return E.T @ M @ E, E.T @ G

    _compare(robot, names, lambda q: parts(q)[0], lambda q: parts(q)[1], n_points=10, seed=2)


@pytest.mark.parametrize("seed", [3, 11])
def test_random_mdh_tree_urdf_matches_the_reference(seed):
    table = random_chain(6, seed, tree=True)
    parents = [j["parent"] for j in table["joints"]]
    assert len(set(parents)) < len(parents)          # really a tree
    text = export_urdf(load_model(BG / "urdf_tree.bg", data={"A": table}))
    robot = UrdfRobot(text)
    ref = LagrangeModel.from_dict(table)
    names = [f"tr_q_{i}" for i in range(1, 7)]
    # the URDF tree has the table's parents
    up = {j["child"]: j["parent"] for j in robot.joints}
    link_of = {j["name"]: j["child"] for j in robot.joints}
    for i, p in enumerate(parents):
        assert up[link_of[names[i]]] == (robot.root if p < 0 else link_of[names[p]])
    _compare(robot, names, ref.mass_matrix, ref.gravity, seed=seed)


def test_upper_body_urdf_matches_the_reference():
    data = json.loads((DATA / "robot.json").read_text())["upper_body"]
    text = export_urdf(load_model(BG / "urdf_upper_body.bg"))
    robot = UrdfRobot(text)
    ref = LagrangeModel.from_dict(data)
    names = [f"body_q_{i}" for i in range(1, 17)]
    _compare(robot, names, ref.mass_matrix, ref.gravity, n_points=10, seed=4)


def test_platform_urdf_matches_the_platform_reference():
    from bondgraph.reference.platform import Platform, PlatformParams

    text = export_urdf(load_model(ROBOTS / "platform.bg"))
    robot = UrdfRobot(text)
    planar = [j for j in robot.joints if j["type"] == "planar"]
    assert robot.root == "world" and len(planar) == 1 and planar[0]["child"] == "base_chassis"
    data = json.loads((DATA / "robot.json").read_text())["platform"]
    assert data["com"] == [0.0, 0.0, 0.0]       # the reference's d = 0
    ref = Platform(PlatformParams(m_c=data["m_c"], I_c=data["I_c"][2][2], m_w=data["m_w"],
                                  I_w=data["I_w"], r_v=data["r_v"], b_v=data["b_v"], d=0.0))
    # the wheels: on the axle at -+b_v/2, spinning about y
    wheels = {j["name"]: j for j in robot.joints if j["name"] in ("theta_r", "theta_l")}
    assert np.allclose(wheels["theta_r"]["p"], [0, -data["b_v"] / 2, 0], atol=1e-15)
    assert np.allclose(wheels["theta_l"]["p"], [0, data["b_v"] / 2, 0], atol=1e-15)
    assert all(np.allclose(j["axis"], [0, 1, 0]) for j in wheels.values())
    n = planar[0]["name"]
    names = [n + ":x", n + ":y", n + ":yaw", "theta_r", "theta_l"]
    # gravity does no work in the plane: G = 0 on both sides, so compare M and G = 0
    rng = np.random.default_rng(7)
    for _ in range(10):
        q = rng.uniform(-3, 3, 5)
        M, G = robot.mass_and_gravity(dict(zip(names, q)))
        order = [robot.coords.index(x) for x in names]
        M, G = M[np.ix_(order, order)], G[order]
        Mr = ref.mass_matrix(q)
        assert np.abs(M - Mr).max() <= TOL * np.abs(Mr).max()
        assert np.abs(G).max() == 0.0


@pytest.mark.parametrize("robot_file, parts", [
    ("mobile_manipulator.bg", {}),
    ("mobile_manipulator_motors.bg", {}),
    pytest.param("mobile_manipulator_hands.bg", {"hands": True}, marks=pytest.mark.slow),
    pytest.param("assistant.bg", {"hands": True, "head": True}, marks=pytest.mark.slow),
])
def test_mobile_robot_urdf_matches_the_mobile_reference(robot_file, parts):
    # the robots of issue 10 (18, 18, 50, 56 DOF) against the unreduced M(q) and G(q) of
    # reference.mobile, q = [x_c, y_c, phi, theta_r, theta_l, q_w1, ...]: the URDF's
    # planar joint gives x_c, y_c, phi and every other joint has the contract's name
    mobile = pytest.importorskip("bondgraph.reference.mobile")
    ref = mobile.MobileManipulator.from_robot(platform=True, **parts)
    robot = UrdfRobot(export_urdf(load_model(ROBOTS / robot_file)))
    planar = next(j["name"] for j in robot.joints if j["type"] == "planar")
    rename = {"x_c": planar + ":x", "y_c": planar + ":y", "phi": planar + ":yaw"}
    names = [rename.get(c, c) for c in ref.coordinate_names]
    assert ref.coordinate_names[:5] == ["x_c", "y_c", "phi", "theta_r", "theta_l"]
    _compare(robot, names, ref.mass_matrix, ref.gravity, n_points=5, seed=3)


def test_gravity_along_another_axis_gets_a_world_joint(tmp_path):
    # g0 along +x of the base: the URDF's world frame is turned so that g is -z
    (tmp_path / "m.bg").write_text((BG / "urdf_tree.bg").read_text()
                                   .replace("MDHTree tr(F = A)", "MDHTree tr(F = A, g0 = [9.81, 0, 0])"))
    table = random_chain(3, 5, tree=True)
    text = export_urdf(load_model(tmp_path / "m.bg", data={"A": table}))
    robot = UrdfRobot(text)
    assert robot.root == "world"
    ref = LagrangeModel.from_dict(dict(table, gravity=[9.81, 0.0, 0.0]))
    _compare(robot, [f"tr_q_{i}" for i in range(1, 4)], ref.mass_matrix, ref.gravity, seed=5)


# ---------------------------------------------------------------------- CLI
def test_cli_writes_a_urdf(tmp_path, capsys):
    out = tmp_path / "finger.urdf"
    assert main(["-q", "export-urdf", str(ROBOTS / "finger.bg"), "-o", str(out)]) == 0
    root = ET.parse(out).getroot()
    assert [j.get("name") for j in root.findall("joint")] == ["q1", "q2", "q3", "q4"]
    assert all(j.get("type") == "continuous" for j in root.findall("joint"))


def test_cli_non_mechanical_model_is_a_located_error(tmp_path, capsys):
    out = tmp_path / "motor.urdf"
    assert main(["-q", "export-urdf", str(ROBOTS / "dc_motor.bg"), "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"{ROBOTS / 'dc_motor.bg'}:6:7: error: model 'DCMotorDrive' has no mechanical tree" in err
    assert "Traceback" not in err and not out.exists()


def test_cli_refuses_to_overwrite_the_model(tmp_path, capsys):
    model = tmp_path / "finger.bg"
    text = (ROBOTS / "finger.bg").read_text().replace('"../library/', '"' + str(ROOT / "library") + "/")
    model.write_text(text)
    link = tmp_path / "finger.urdf"
    link.symlink_to(model)
    for target in (model, link):
        assert main(["-q", "export-urdf", str(model), "-o", str(target)]) == 2
        err = capsys.readouterr().err
        assert "refusing to overwrite the model file" in err or "input" in err, err
    assert model.read_text() == text


def test_cli_usage_errors(tmp_path, capsys):
    assert main(["-q", "export-urdf", str(ROBOTS / "finger.bg")]) == 2          # no -o
    assert main(["-q", "export-urdf", str(ROBOTS / "finger.bg"), "-o", str(tmp_path / "x.txt")]) == 2
    assert main(["-q", "export-urdf", str(tmp_path / "missing.bg"), "-o", str(tmp_path / "x.urdf")]) != 0
    assert "Traceback" not in capsys.readouterr().err


def test_a_body_welded_to_the_base_is_no_tree():
    from bondgraph.lang import load_model_text

    text = """
import mdh_chain
import rigid_link
model Welded {
    FixedBase base
    RigidLink body
    FreeEnd a
    base.w -> body.w
    base.v -> body.origin
    body.next -> a.v
}
"""
    with pytest.raises(ExportError) as info:
        export_urdf(load_model_text(text, "welded.bg"))
    assert "no mechanical tree" in info.value.message
    assert info.value.span is not None and info.value.span.line == 4


def test_a_tree_without_a_base_is_a_located_error():
    with pytest.raises(ExportError) as info:
        export_urdf(load_model(ROOT / "library" / "hand.bg", top="Hand"))
    assert "has revolute joints but no base: bond the base ports" in info.value.message
    assert info.value.span.file.endswith("hand.bg") and info.value.span.line > 1


def test_a_body_off_the_tree_is_a_located_error():
    from bondgraph.lang import load_model_text

    text = """
import mdh_chain
import rigid_link
import finger
model Loose {
    FixedBase palm
    Finger f
    palm.w -> f.base_w
    palm.v -> f.base_v
    RigidLink body
    FreeEnd a
    FreeEnd b
    body.w -> a.w
    body.origin -> b.v
}
"""
    with pytest.raises(ExportError) as info:
        export_urdf(load_model_text(text, "loose.bg"))
    assert "'body.inertia' is a 3-D inertia not connected to the tree" in info.value.message
    assert info.value.span is not None and info.value.span.file.endswith("rigid_link.bg")


def test_origin_rpy_round_trips_near_gimbal_lock():
    # the exporter's roll-pitch-yaw, rebuilt by this file's own Rz Ry Rx, at and near pitch = +-90 deg
    from bondgraph.export.urdf import _rpy as to_rpy

    rng = np.random.default_rng(8)
    for k in range(300):
        r, p, y = rng.uniform(-3, 3, 3)
        if k % 3 == 0:
            p = math.copysign(math.pi / 2, p)
        elif k % 3 == 1:
            p = math.copysign(math.pi / 2, p) * (1 - 1e-13)
        R = _rpy(r, p, y)
        assert np.abs(_rpy(*to_rpy(R)) - R).max() < 1e-14


def test_a_chain_built_in_python_is_read_the_same_way():
    # bondgraph.mechanics names its elements differently (link1.J, link1.m ...): the
    # tree is recovered from what the elements do, not from their names
    from bondgraph.mechanics import add_serial_chain
    from bondgraph.model import Model

    table = random_chain(5, 21)
    m = Model("pychain")
    add_serial_chain(m, table)
    robot = UrdfRobot(export_urdf(m))
    ref = LagrangeModel.from_dict(table)
    # at a fixed base add_serial_chain drops the first row's a, d (a constant shift of
    # the whole chain, which changes neither M nor G)
    _compare(robot, [f"q{i}" for i in range(1, 6)], ref.mass_matrix, ref.gravity, seed=9)


def test_two_children_on_a_zero_junction_port_are_refused():
    # MDHChain.base_v is a 0-junction (velocities add there): a second chain bonded to
    # it is a different model (issue 10), and the exporter says where
    from bondgraph.lang import load_model_text

    text = """
import mdh_chain
import finger
model Two {
    FixedBase palm
    Finger f1
    Finger f2
    palm.w -> f1.base_w
    palm.v -> f1.base_v
    f1.base_w -> f2.base_w
    f1.base_v -> f2.base_v
}
"""
    with pytest.raises(ExportError) as info:
        export_urdf(load_model_text(text, "two.bg"))
    msg = info.value.message
    assert "is not fixed by any point velocity of its parent" in msg and "0-junction" in msg
    assert info.value.span is not None


def test_a_closed_kinematic_loop_is_refused():
    from bondgraph.lang import load_model_text

    text = """
import mdh_chain
import finger
import mount
model Loop {
    FixedBase palm
    Finger f
    palm.w -> f.base_w
    palm.v -> f.base_v
    Mount back
    f.chain.link[4].w -> back.parent_w
    f.chain.link[4].next -> back.parent_v
    back.w -> f.chain.link[2].w
    back.v -> f.chain.link[2].next
}
"""
    with pytest.raises(ExportError) as info:
        export_urdf(load_model_text(text, "loop.bg"))
    assert "close a kinematic loop" in info.value.message
    assert info.value.span is not None


# ------------------------------------------------------------------ mutations
_FINGER = None


def _finger_model():
    global _FINGER
    if _FINGER is None:
        _FINGER = load_model(ROBOTS / "finger.bg")
    return _FINGER


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_mutated_models_raise_only_export_errors(data):
    # cut bonds and scramble constant moduli of the finger: the exporter either writes a
    # URDF that ElementTree reads, or raises ExportError; never anything else
    import copy

    m = copy.deepcopy(_finger_model())
    for _ in range(data.draw(st.integers(0, 2))):
        bond = m.bonds[data.draw(st.integers(0, len(m.bonds) - 1))]
        for port in (bond.tail, bond.head):
            port.bond = None
        m.bonds.remove(bond)
    tfs = [e for e in m.elements.values() if e.kind == "TF" and not e.value.free_symbols]
    for _ in range(data.draw(st.integers(0, 2))):
        el = tfs[data.draw(st.integers(0, len(tfs) - 1))]
        r, c = el.value.shape
        el.value = sp.Matrix(r, c, data.draw(st.lists(st.floats(-2, 2), min_size=r * c, max_size=r * c)))
    try:
        text = export_urdf(m)
    except ExportError:
        return
    ET.fromstring(text)


def test_cli_help(capsys):
    assert main(["export-urdf", "--help"]) == 0
    out = capsys.readouterr().out
    assert "usage: bondgraph export-urdf" in out and "exit codes" in out
    assert main(["--help"]) == 0
    assert "export-urdf" in capsys.readouterr().out


@pytest.mark.parametrize("follows", [True, False])
def test_gravity_that_does_not_follow_a_mounted_tree_is_a_warning(follows):
    # a finger mounted on a 1-joint chain with a horizontal axis: its R_base must turn
    # with that joint (the issue-10 kind of silent error); at q = 0 both versions agree
    # (the lower link's world orientation is Rx(pi/2) there)
    from bondgraph.lang import load_model_text

    lower = {"joints": [dict(random_chain(1, 4)["joints"][0], alpha=math.pi / 2, theta_offset=0.0,
                             a=0.0, d=0.0)],
             "tip": {"parent": 0, "alpha": 0.0, "a": 0.1, "d": 0.0, "theta_offset": 0.0}}
    text = f"""
import mdh_chain
import finger
import mount
model Carried {{
    data L = "data/finger.json"
    FixedBase base
    MDHChain lower(F = L)
    base.w -> lower.base_w
    base.v -> lower.base_v
    Mount m(p = [0.1, 0, 0])
    lower.tip_w -> m.parent_w
    lower.tip_v -> m.parent_v
    Finger upper(R_base = {'lower.R0[1]' if follows else 'rotx(pi / 2)'})
    m.w -> upper.base_w
    m.v -> upper.base_v
    Se t = 0
    t -> lower.joint[1].drive
}}
"""
    out = export_urdf(load_model_text(text, "carried.bg", data={"L": lower}))
    UrdfRobot(out)
    warned = "<!-- warning: the model's gravity forces follow the tree at q = 0 but not" in out
    assert warned != follows
