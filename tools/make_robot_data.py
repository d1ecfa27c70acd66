"""Write library/data/robot.json: the parameters of the personal assistant robot.

This script is the one place where the robot's numbers are chosen.  Thesis
values are converted to SI here and cited; every value the thesis does not give
is marked CHOSEN with its reason.  Run it from the repository root:

    python3 tools/make_robot_data.py

Schema: each kinematic table (``upper_body``, ``head``) is a table in the schema
of ``data/finger.json`` (rows with name, parent, alpha, a, d, theta_offset,
mass, com, inertia; docs/reference_model.md), so ``MDHTree`` and
``bondgraph.reference.LagrangeModel.from_dict`` read the same rows.  A
``mount`` is a constant transform [R p; 0 1]: the pose of a child frame in a
body frame (R: child axes as columns, in the body frame; p: child origin).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

DEG = math.pi / 180.0
KGMM2 = 1e-6        # 1 kg*mm^2 = 1e-6 kg*m^2 (Table 2.6 unit)

# Lengths L1..L8 of Table 3.1.  Fig 2.2, which gives them, has no numbers in
# our copy: CHOSEN for a 1.5 m robot (the values of the independent check).
L = {"L1": 0.50, "L2": 0.40, "L3": 0.15, "L4": 0.05,
     "L5": 0.08, "L6": 0.20, "L7": 0.25, "L8": 0.03}

# Table 2.6: mass [kg], (Ixx, Iyy, Izz) [kg*mm^2] about the COM, products zero.
TABLE_2_6 = {
    "Head": (2.0, (1.452e4, 1.196e4, 1.177e4)),
    "Neck": (2.0, (3180.97, 3020.63, 2687.458)),
    "Upper body": (10.0, (1.608e5, 2.419e5, 2.096e5)),
    "Waist": (6.0, (2.112e4, 2.118e4, 1.87e4)),
    "Lower body": (50.0, (1.796e7, 1.961e7, 2.83e7)),
    "Arm1": (2.477, (9152.28, 6142.9, 6363.91)),
    "Arm2": (1.192, (4041.89, 1086.44, 4465.585)),
    "Arm3": (0.57, (1436.32, 1133.86, 939.69)),
    "Arm4": (0.898, (607.69, 3698.59, 3851.59)),
    "Wrist1": (0.273, (103.248, 163.444, 218.373)),
    "Wrist2": (0.096, (26.087, 11.966, 30.698)),
    "Wrist3(no fingers)": (0.3, (657.051, 792.638, 1326.87)),
}


def inertia(part: str) -> list[list[float]]:
    ixx, iyy, izz = TABLE_2_6[part][1]
    return [[ixx * KGMM2, 0.0, 0.0], [0.0, iyy * KGMM2, 0.0], [0.0, 0.0, izz * KGMM2]]


def mdh_p(alpha: float, a: float, d: float) -> list[float]:
    """Origin of a child frame in its parent frame, eq. (3.4): (a, -d sin alpha, d cos alpha)."""
    return [a, -d * math.sin(alpha), d * math.cos(alpha)]


def row(name, parent, alpha_deg, a, theta_deg, d, part, com, table_row, notes=""):
    mass = TABLE_2_6[part][0]
    return {
        "name": name, "parent": parent,
        "alpha": alpha_deg * DEG, "a": a, "d": d, "theta_offset": theta_deg * DEG,
        "mass": mass, "com": [float(c) for c in com], "inertia": inertia(part),
        "notes": (f"Table 3.1 row {table_row}: alpha={alpha_deg:g} deg, a={a:g} m, "
                  f"q(offset)={theta_deg:g} deg, d={d:g} m; body '{part}' of Table 2.6 "
                  f"(mass {mass:g} kg, Ixx,Iyy,Izz = {', '.join(f'{v:g}' for v in TABLE_2_6[part][1])} "
                  f"kg*mm^2); com CHOSEN" + (f"; {notes}" if notes else "")),
    }


def half(p):
    return [0.5 * c for c in p]


def upper_body() -> dict:
    L1, L2, L3, L4, L5, L6, L7, L8 = (L[k] for k in ("L1", "L2", "L3", "L4", "L5", "L6", "L7", "L8"))
    # Arm rows 3-4 ... 8-9 (Table 3.1, the same for both arms): alpha, a, q, d
    arm_rows = [(-90, 0.0, 90, 0.0), (-90, 0.0, -90, L5 + L6), (-90, 0.0, -90, 0.0),
                (-90, L7, 180, 0.0), (-90, -L8, 90, 0.0), (-90, 0.0, -90, 0.0)]
    arm_parts = ["Arm1", "Arm2", "Arm3", "Arm4", "Wrist1", "Wrist2", "Wrist3(no fingers)"]
    arm_labels = ["3-4", "4-5", "5-6", "6-7", "7-8", "8-9"]
    # COM of an arm body: CHOSEN at half the way to the next joint origin (eq. 3.4),
    # plus 1 cm along y_i, so that no COM lies on a joint axis; Wrist3 (the palm
    # without fingers): 4 cm along z_9, towards the hand mount.
    nexts = [mdh_p(r[0] * DEG, r[1], r[3]) for r in arm_rows]
    coms = [[p[0] / 2, p[1] / 2 + 0.01, p[2] / 2] for p in nexts] + [[0.0, 0.0, 0.04]]
    rows = [
        row("q_w1", -1, 0, 0.0, 0, L1 + L2, "Waist", [0.0, 0.0, -L2 / 2], "0-1",
            "waist yaw about the vertical z_0; COM L2/2 below frame 1"),
        row("q_w2", 0, -90, 0.0, -90, 0.0, "Upper body", [L3 / 2, 0.0, 0.0], "1-2",
            "waist pitch; at q = 0 x_2 is up, y_2 forward, z_2 to the left; COM L3/2 up x_2"),
    ]
    for side, sign, first in (("r", -1.0, "2-3"), ("l", 1.0, "2-3'")):
        base = len(rows)
        d1 = sign * (L3 + L4)
        rows.append(row(f"q_{side}1", 1, 0, L3, 0, d1, arm_parts[0], coms[0], first,
                        "right arm at d = -(L3+L4)" if side == "r" else "left arm at d = +(L3+L4)"))
        for j, (alpha, a, q, d) in enumerate(arm_rows):
            rows.append(row(f"q_{side}{j + 2}", base + j, alpha, a, q, d, arm_parts[j + 1],
                            coms[j + 1], arm_labels[j] + ("'" if side == "l" else "")))
    return {
        "name": "upper_body",
        "source": "Yang Qian (2013) thesis: Table 3.1 (MDH, 3.1.2.2), Table 2.6 (masses, inertias, 2.2.4.2)",
        "units": "SI: m, kg, kg*m^2, rad, m/s^2",
        "gravity": [0.0, 0.0, -9.81],
        "joints": rows,
        "tip": {"name": "right_wrist", "parent": 8, "alpha": 0.0, "a": 0.0, "d": 0.0,
                "theta_offset": 0.0, "notes": "frame 9 of the right arm (no mass of its own)"},
        "notes": [
            "Joint order: waist q_w1, q_w2; right arm q_r1..q_r7; left arm q_l1..q_l7 (the order of Fig 3.41).",
            "Rows 0-1 and 1-2 are the waist; 2-3 (right) and 2-3' (left) both have parent q_w2; "
            "rows 3-4 ... 8-9 repeat for each arm.",
            "Frame 0 is the waist mount on the platform (see 'platform.waist_mount').",
            "Table 3.1 column 'q' is the constant theta_offset: theta_i = q_i + theta_offset_i.",
            "Principal axes of Table 2.6 are taken parallel to MDH frame i; products of inertia zero (Table 2.6).",
            "Bodies: joint i carries body i: q_w1 the Waist, q_w2 the Upper body, then Arm1-4, Wrist1-3.",
        ],
    }


def head() -> dict:
    # Neck pan (about the vertical z of the neck base N), neck tilt, and per eye
    # a tilt about the head's lateral axis and a pan.  The thesis gives masses
    # (Table 2.6: Neck, Head) but no kinematics: all rows CHOSEN.
    def eye(name, parent, alpha_deg, a, d, notes):
        m, r = 0.05, 0.0125                       # CHOSEN: 50 g sphere of radius 12.5 mm
        i = 0.4 * m * r * r
        return {"name": name, "parent": parent, "alpha": alpha_deg * DEG, "a": a, "d": d,
                "theta_offset": 0.0, "mass": m, "com": [0.0, 0.0, 0.0],
                "inertia": [[i, 0.0, 0.0], [0.0, i, 0.0], [0.0, 0.0, i]],
                "notes": "CHOSEN (no eye data in the thesis): solid sphere 0.05 kg, r = 12.5 mm; " + notes}
    rows = [
        row("q_n1", -1, 0, 0.0, 0, 0.06, "Neck", [0.0, 0.0, -0.03], "(none)",
            "CHOSEN: neck pan about the vertical z_N, frame 1 6 cm above the neck base"),
        row("q_n2", 0, -90, 0.0, 0, 0.0, "Head", [0.06, -0.05, 0.0], "(none)",
            "CHOSEN: neck tilt about the lateral axis; head COM 6 cm forward, 5 cm up (y_2 points down)"),
        eye("q_er1", 1, 0, 0.08, -0.03, "right eye tilt: 8 cm forward, 3 cm to the right of the neck axis"),
        eye("q_er2", 2, 90, 0.0, 0.0, "right eye pan about the vertical"),
        eye("q_el1", 1, 0, 0.08, 0.03, "left eye tilt: 8 cm forward, 3 cm to the left"),
        eye("q_el2", 4, 90, 0.0, 0.0, "left eye pan about the vertical"),
    ]
    return {
        "name": "head",
        "source": "masses and inertias of Neck and Head: thesis Table 2.6; kinematics and eyes CHOSEN",
        "units": "SI: m, kg, kg*m^2, rad, m/s^2",
        "gravity": [0.0, 0.0, -9.81],
        "joints": rows,
        "tip": {"name": "head", "parent": 1, "alpha": 0.0, "a": 0.0, "d": 0.0, "theta_offset": 0.0},
        "notes": ["Frame 0 is the neck base N (see 'neck_mount'): x_N forward, y_N left, z_N up.",
                  "Joint order: neck pan q_n1, neck tilt q_n2, right eye q_er1, q_er2, left eye q_el1, q_el2."],
    }


def robot() -> dict:
    L3, L4 = L["L3"], L["L4"]
    m_c, (ixx, iyy, izz) = TABLE_2_6["Lower body"]
    r_v, m_w = 0.1, 2.0
    return {
        "name": "assistant",
        "source": ("Yang Qian, Design and Control of a Personal Assistant Robot (2013): Tables 2.6, 3.1, "
                   "sections 2.2.4.2, 3.1.2, 3.2.5-3.2.6.  Generated by tools/make_robot_data.py."),
        "units": "SI: m, kg, kg*m^2, rad, m/s^2",
        "gravity": [0.0, 0.0, -9.81],
        "lengths": dict(L, notes="Table 3.1 uses L1..L8; Fig 2.2 has no values in our copy. CHOSEN for a "
                                 "1.5 m robot: L1 lower body above the axle, L2 waist, L3 torso to the "
                                 "shoulder axis, L3+L4 half shoulder width, L5+L6 upper arm, L7 forearm, "
                                 "L8 wrist offset."),
        "platform": {
            "m_c": m_c, "I_c": [[ixx * KGMM2, 0.0, 0.0], [0.0, iyy * KGMM2, 0.0], [0.0, 0.0, izz * KGMM2]],
            "com": [0.0, 0.0, 0.0],
            "r_v": r_v, "b_v": 0.5, "m_w": m_w, "I_w": 0.5 * m_w * r_v ** 2,
            "waist_mount": {"R": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "p": [0.0, 0.0, 0.0]},
            "notes": [
                "Body frame B: origin at the midpoint of the driving-wheel axle, x_B forward, z_B up.",
                "m_c, I_c: Table 2.6 'Lower body' (50 kg; 1.796e7, 1.961e7, 2.83e7 kg*mm^2), taken as the "
                "chassis without the driving wheels.",
                "com: the thesis's constraint (3.1) is written for the COM, so the chassis COM is on the "
                "axle midpoint (its height does not enter the planar dynamics).",
                "r_v = 0.1 m, b_v = 0.5 m (wheel radius, distance between the driving wheels): CHOSEN, "
                "the thesis names them without values.",
                "m_w = 2 kg per driving wheel at +-b_v/2 on the axle, I_w = m_w r_v^2 / 2 about the axle "
                "(solid disc): CHOSEN.  Each wheel's own inertia about a vertical axis is neglected.",
                "Casters: massless and frictionless (issue 10).",
                "waist_mount: frame 0 of Table 3.1 in frame B, CHOSEN coincident (the waist axis passes "
                "through the axle midpoint; row 0-1 then puts frame 1 L1+L2 above the axle).",
            ],
        },
        "upper_body": upper_body(),
        "head": head(),
        "neck_mount": {
            "body": "q_w2",
            "R": [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            "p": [L3 + L4, 0.0, 0.0],
            "notes": "CHOSEN: the neck base N on the upper body (frame 2) at x_2 = L3 + L4 (above the "
                     "shoulders); x_N = y_2 (forward), y_N = z_2 (left), z_N = x_2 (up).",
        },
        "hand_mounts": {
            "right": {"body": "q_r7", "R": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                      "p": [0.0, 0.0, 0.06]},
            "left": {"body": "q_l7", "R": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                     "p": [0.0, 0.0, 0.06]},
            "notes": "CHOSEN: the palm frame P of data/hand.json on Wrist3 (frame 9), parallel, 6 cm along "
                     "z_9.  The hand's fingers are data/hand.json + data/finger.json (Tables 2.7, 3.2, 3.3).",
        },
    }


def main() -> None:
    out = Path(__file__).resolve().parent.parent / "library" / "data" / "robot.json"
    text = json.dumps(robot(), indent=1) + "\n"
    out.write_text(text, encoding="utf-8")
    print(f"wrote {out} ({len(text)} bytes)")


if __name__ == "__main__":
    main()
