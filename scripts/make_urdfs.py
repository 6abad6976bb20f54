"""Generator for robots/panda.urdf and robots/panda_poker.urdf from Franka's published figures (run from the repo root)."""

import numpy as np

PI = np.pi
OUT = "robots/"

# ---- Franka Panda arm: kinematic, limit and inertial figures from franka_ros franka_description
ARM_LINKS = {
    "panda_link0": dict(
        com=(-0.041018, -0.00014, 0.049974),
        m=0.629769,
        I=(0.00315, 8.2904e-07, 0.00015, 0.00388, 8.2299e-06, 0.004285),
    ),
    "panda_link1": dict(
        com=(0.003875, 0.002081, -0.04762),
        m=4.970684,
        I=(0.70337, -0.000139, 0.006772, 0.70661, 0.019169, 0.009117),
    ),
    "panda_link2": dict(
        com=(-0.003141, -0.02872, 0.003495),
        m=0.646926,
        I=(0.007962, -0.003925, 0.010254, 0.02811, 0.000704, 0.025995),
    ),
    "panda_link3": dict(
        com=(2.7518e-02, 3.9252e-02, -6.6502e-02),
        m=3.228604,
        I=(0.037242, -0.004761, -0.011396, 0.036155, -0.012805, 0.01083),
    ),
    "panda_link4": dict(
        com=(-5.317e-02, 1.04419e-01, 2.7454e-02),
        m=3.587895,
        I=(0.025853, 0.007796, -0.001332, 0.019552, 0.008641, 0.028323),
    ),
    "panda_link5": dict(
        com=(-1.1953e-02, 4.1065e-02, -3.8437e-02),
        m=1.225946,
        I=(0.035549, -0.002117, -0.004037, 0.029474, 0.000229, 0.008627),
    ),
    "panda_link6": dict(
        com=(6.0149e-02, -1.4117e-02, -1.0517e-02),
        m=1.666555,
        I=(0.001964, 0.000109, -0.001158, 0.004354, 0.000341, 0.005433),
    ),
    "panda_link7": dict(
        com=(1.0517e-02, -4.252e-03, 6.1597e-02),
        m=0.735522,
        I=(0.012516, -0.000428, -0.001196, 0.010027, -0.000741, 0.004815),
    ),
}
# name, parent, child, xyz, rpy, lower, upper, effort, velocity
ARM_JOINTS = [
    (
        "panda_joint1",
        "panda_link0",
        "panda_link1",
        (0, 0, 0.333),
        (0, 0, 0),
        -2.8973,
        2.8973,
        87.0,
        2.175,
    ),
    (
        "panda_joint2",
        "panda_link1",
        "panda_link2",
        (0, 0, 0),
        (-PI / 2, 0, 0),
        -1.7628,
        1.7628,
        87.0,
        2.175,
    ),
    (
        "panda_joint3",
        "panda_link2",
        "panda_link3",
        (0, -0.316, 0),
        (PI / 2, 0, 0),
        -2.8973,
        2.8973,
        87.0,
        2.175,
    ),
    (
        "panda_joint4",
        "panda_link3",
        "panda_link4",
        (0.0825, 0, 0),
        (PI / 2, 0, 0),
        -3.0718,
        -0.0698,
        87.0,
        2.175,
    ),
    (
        "panda_joint5",
        "panda_link4",
        "panda_link5",
        (-0.0825, 0.384, 0),
        (-PI / 2, 0, 0),
        -2.8973,
        2.8973,
        12.0,
        2.61,
    ),
    (
        "panda_joint6",
        "panda_link5",
        "panda_link6",
        (0, 0, 0),
        (PI / 2, 0, 0),
        -0.0175,
        3.7525,
        12.0,
        2.61,
    ),
    (
        "panda_joint7",
        "panda_link6",
        "panda_link7",
        (0.088, 0, 0),
        (PI / 2, 0, 0),
        -2.8973,
        2.8973,
        12.0,
        2.61,
    ),
]
# primitive collision model, fitted offline to Franka's collision meshes (link frames, metres)
# capsule: (a, b, radius) segment end points; box: (centre, size)
ARM_COLL = {
    "panda_link0": [("box", (-0.041, 0.0, 0.07), (0.226, 0.19, 0.14))],
    "panda_link1": [("capsule", (0.0, 0.0, -0.141), (0.002, -0.055, 0.004), 0.076)],
    "panda_link2": [("capsule", (0.0, 0.002, 0.054), (0.0, -0.142, 0.0), 0.076)],
    "panda_link3": [("capsule", (0.083, 0.043, 0.001), (0.001, 0.0, -0.081), 0.069)],
    "panda_link4": [("capsule", (0.0, 0.0, 0.043), (-0.082, 0.084, 0.0), 0.069)],
    "panda_link5": [("capsule", (0.0, 0.064, 0.003), (0.0, 0.012, -0.237), 0.068)],
    "panda_link6": [
        ("capsule", (0.077, -0.02, 0.001), (0.009, 0.008, 0.005), 0.064),
        ("capsule", (0.067, 0.052, 0.008), (0.096, 0.043, -0.001), 0.047),
    ],
    "panda_link7": [("capsule", (-0.005, -0.005, 0.073), (0.033, 0.033, 0.081), 0.05)],
}


def f(x):
    x = float(x)
    if abs(x) < 1e-15:
        return "0"
    s = repr(round(x, 12)) if abs(x - round(x, 9)) < 1e-13 else repr(x)
    return s[:-2] if s.endswith(".0") else s


def v(xs):
    return " ".join(f(x) for x in xs)


def rpy_from_R(R):
    # URDF: R = Rz(yaw) Ry(pitch) Rx(roll)
    pitch = np.arctan2(-R[2, 0], np.hypot(R[0, 0], R[1, 0]))
    roll = np.arctan2(R[2, 1], R[2, 2])
    yaw = np.arctan2(R[1, 0], R[0, 0])
    return roll, pitch, yaw


def R_from_rpy(r, p, y):
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def z_to(d):
    d = d / np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    c = z @ d
    w = np.cross(z, d)
    s = np.linalg.norm(w)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = w / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    ang = np.arctan2(s, c)
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def geom_xml(kind, tag, name, xyz, rpy, geom, material=None):
    mat = f'\n      <material name="{material}"/>' if (material and tag == "visual") else ""
    return (
        f'    <!-- {name} -->\n    <{tag}>\n      <origin xyz="{v(xyz)}" rpy="{v(rpy)}"/>\n'
        f"      <geometry>\n        {geom}\n      </geometry>{mat}\n    </{tag}>\n"
    )


def prims_xml(link, prims, material):
    out = ""
    for i, p in enumerate(prims):
        items = []
        if p[0] == "capsule":
            a, b, r = np.array(p[1], float), np.array(p[2], float), p[3]
            mid, L = (a + b) / 2, np.linalg.norm(b - a)
            rpy = rpy_from_R(z_to(b - a))
            assert np.allclose(R_from_rpy(*rpy)[:, 2], (b - a) / L)
            items.append(
                (f"{link}_capsule{i}", mid, rpy, f'<cylinder radius="{f(r)}" length="{f(L)}"/>')
            )
            items.append((f"{link}_capsule{i}_end_a", a, (0, 0, 0), f'<sphere radius="{f(r)}"/>'))
            items.append((f"{link}_capsule{i}_end_b", b, (0, 0, 0), f'<sphere radius="{f(r)}"/>'))
        elif p[0] == "box":
            items.append((f"{link}_box{i}", p[1], (0, 0, 0), f'<box size="{v(p[2])}"/>'))
        elif p[0] == "cylinder":
            items.append(
                (
                    f"{link}_cylinder{i}",
                    p[1],
                    (0, 0, 0),
                    f'<cylinder radius="{f(p[2])}" length="{f(p[3])}"/>',
                )
            )
        for tag in ("visual", "collision"):
            for name, xyz, rpy, g in items:
                out += geom_xml(p[0], tag, name, xyz, rpy, g, material)
    return out


def inertial_xml(com, m, I):
    ixx, ixy, ixz, iyy, iyz, izz = I
    return (
        f'    <inertial>\n      <origin xyz="{v(com)}" rpy="0 0 0"/>\n      <mass value="{f(m)}"/>\n'
        f'      <inertia ixx="{f(ixx)}" ixy="{f(ixy)}" ixz="{f(ixz)}" iyy="{f(iyy)}" iyz="{f(iyz)}" izz="{f(izz)}"/>\n'
        f"    </inertial>\n"
    )


def link_xml(name, prims=(), inertial=None, material="panda_white", comment=None):
    c = f"  <!-- {comment} -->\n" if comment else ""
    body = prims_xml(name, prims, material) + (inertial_xml(*inertial) if inertial else "")
    if not body:
        return c + f'  <link name="{name}"/>\n'
    return c + f'  <link name="{name}">\n{body}  </link>\n'


def fixed_xml(name, parent, child, xyz=(0, 0, 0), rpy=(0, 0, 0), comment=None):
    c = f"  <!-- {comment} -->\n" if comment else ""
    return (
        c
        + f'  <joint name="{name}" type="fixed">\n    <parent link="{parent}"/>\n    <child link="{child}"/>\n'
        f'    <origin xyz="{v(xyz)}" rpy="{v(rpy)}"/>\n  </joint>\n'
    )


def arm_xml():
    s = ""
    for ln, d in ARM_LINKS.items():
        s += link_xml(
            ln,
            ARM_COLL[ln],
            (d["com"], d["m"], d["I"]),
            material="panda_grey" if ln == "panda_link0" else "panda_white",
        )
    for name, parent, child, xyz, rpy, lo, hi, eff, vel in ARM_JOINTS:
        s += (
            f'  <joint name="{name}" type="revolute">\n    <parent link="{parent}"/>\n    <child link="{child}"/>\n'
            f'    <origin xyz="{v(xyz)}" rpy="{v(rpy)}"/>\n    <axis xyz="0 0 1"/>\n'
            f'    <limit lower="{f(lo)}" upper="{f(hi)}" effort="{f(eff)}" velocity="{f(vel)}"/>\n'
            f'    <dynamics damping="0.003" friction="0.0"/>\n  </joint>\n'
        )
    s += link_xml("panda_link8", comment="flange: 0.107 m along panda_link7 z")
    s += fixed_xml("panda_joint8", "panda_link7", "panda_link8", (0, 0, 0.107))
    return s


HEADER = """<?xml version="1.0"?>
<!--
  {title}
  Part of scope_torch (robots/README.md describes the frames). Kinematic, joint-limit and arm
  inertial figures: Franka Emika franka_ros / franka_description (Apache-2.0). Collision and
  visual geometry: primitives (capsules = cylinder + two end spheres of the same radius,
  boxes, cylinders) fitted to Franka's collision meshes; no meshes are needed.
  Generated once by a script; edit the figures consistently if you change them.
-->
<robot name="{name}">
  <material name="panda_white"><color rgba="0.9 0.9 0.9 1"/></material>
  <material name="panda_grey"><color rgba="0.3 0.3 0.3 1"/></material>
  <material name="printed"><color rgba="0.2 0.4 0.8 1"/></material>
"""


def box_inertia(m, size):
    x, y, z = size
    return np.diag([m * (y * y + z * z) / 12, m * (x * x + z * z) / 12, m * (x * x + y * y) / 12])


def composite(parts):
    """parts: (mass, centre, 3x3 inertia about own centre) -> (m, com, I about com)."""
    m = sum(p[0] for p in parts)
    com = sum(p[0] * np.array(p[1]) for p in parts) / m
    I = np.zeros((3, 3))
    for mi, ci, Ii in parts:
        r = np.array(ci) - com
        I += Ii + mi * (r @ r * np.eye(3) - np.outer(r, r))
    return m, com, I


def I6(I):
    return (I[0, 0], I[0, 1], I[0, 2], I[1, 1], I[1, 2], I[2, 2])


def gripper():
    s = HEADER.format(
        title="Franka Panda with the Franka Hand and SCOPE's custom square-pad fingers.",
        name="panda",
    )
    s += arm_xml()
    s += link_xml(
        "panda_hand",
        [("box", (0.0, -0.002, 0.02), (0.064, 0.204, 0.092))],
        ((-0.01, 0, 0.03), 0.73, (0.001, 0, 0, 0.0025, 0, 0.0017)),
        comment="Franka Hand (inertial as published); z = approach, fingers move along +-y",
    )
    s += fixed_xml("panda_hand_joint", "panda_link8", "panda_hand", rpy=(0, 0, -PI / 4))
    # custom fingers (left finger frame; right finger mirrored in y). Pad inner face at y = 0,
    # so the gripper width (distance between the pad faces) is q1 + q2 = 2 q.
    boxes = [
        ((0, 0.0185, 0.011), (0.022, 0.015, 0.020)),  # screw mount on the finger carriage
        ((0, 0.0095, 0.0285), (0.018, 0.013, 0.015)),  # stem
        ((0, 0.004, 0.045), (0.018, 0.008, 0.018)),
    ]  # 18 mm x 18 mm pad, face at y = 0
    vols = [np.prod(b[1]) for b in boxes]
    mtot = 0.015
    parts = [
        (mtot * vi / sum(vols), b[0], box_inertia(mtot * vi / sum(vols), b[1]))
        for vi, b in zip(vols, boxes)
    ]
    m, com, I = composite(parts)
    for side, sgn in (("left", 1), ("right", -1)):
        prims = [("box", (c[0], sgn * c[1], c[2]), sz) for c, sz in boxes]
        Is = I.copy()
        Is[0, 1] *= sgn
        Is[1, 0] *= sgn
        Is[1, 2] *= sgn
        Is[2, 1] *= sgn
        s += link_xml(
            f"panda_{side}finger",
            prims,
            ((com[0], sgn * com[1], com[2]), m, I6(Is)),
            material="printed",
            comment=f"custom finger ({side}, {'+' if sgn > 0 else '-'}y): 3D-printed, 15 g; pad face at y = 0 of this frame",
        )
    for j, side, ax in (
        ("panda_finger_joint1", "left", "0 1 0"),
        ("panda_finger_joint2", "right", "0 -1 0"),
    ):
        mimic = '\n    <mimic joint="panda_finger_joint1"/>' if j.endswith("2") else ""
        s += (
            f'  <joint name="{j}" type="prismatic">\n    <parent link="panda_hand"/>\n    <child link="panda_{side}finger"/>\n'
            f'    <origin xyz="0 0 0.0584" rpy="0 0 0"/>\n    <axis xyz="{ax}"/>\n'
            f'    <limit lower="0.0" upper="0.04" effort="100" velocity="0.2"/>{mimic}\n'
            f'    <dynamics damping="0.3"/>\n  </joint>\n'
        )
    s += link_xml("panda_ee", comment="end-effector frame E: centre between the two pad faces")
    s += fixed_xml("panda_ee_joint", "panda_hand", "panda_ee", (0, 0, 0.1034))
    s += "</robot>\n"
    open(OUT + "panda.urdf", "w").write(s)
    print("finger", m, com, I6(I))


def poker():
    s = HEADER.format(
        title="Franka Panda poking arm: ATI Gamma-like force-torque sensor and poker mount on the flange.",
        name="panda_poker",
    )
    s += arm_xml()
    # ATI Gamma SI-65-5-like: 75.4 mm diameter, 33.3 mm tall, 0.255 kg, solid-cylinder inertia
    r, h, m = 0.0377, 0.0333, 0.255
    Is = (m * (3 * r * r + h * h) / 12, 0, 0, m * (3 * r * r + h * h) / 12, 0, m * r * r / 2)
    s += link_xml(
        "ft_sensor_body",
        [("cylinder", (0, 0, h / 2), r, h)],
        ((0, 0, h / 2), m, Is),
        material="panda_grey",
        comment="ATI Gamma-like F/T sensor body on the flange (same yaw as the Franka Hand)",
    )
    s += fixed_xml("ft_sensor_mount_joint", "panda_link8", "ft_sensor_body", rpy=(0, 0, -PI / 4))
    s += link_xml("ft_sensor", comment="measurement frame: centre of the sensor's tool-side face")
    s += fixed_xml("ft_sensor_joint", "ft_sensor_body", "ft_sensor", (0, 0, h))
    rm, hm, mm = 0.03, 0.010, 0.03
    Im = (
        mm * (3 * rm * rm + hm * hm) / 12,
        0,
        0,
        mm * (3 * rm * rm + hm * hm) / 12,
        0,
        mm * rm * rm / 2,
    )
    s += link_xml(
        "poker_mount",
        [("cylinder", (0, 0, hm / 2), rm, hm)],
        ((0, 0, hm / 2), mm, Im),
        material="printed",
        comment="3D-printed poker mount plate on the sensor's tool side",
    )
    s += fixed_xml("poker_mount_joint", "ft_sensor", "poker_mount")
    s += link_xml(
        "panda_ee",
        comment="end-effector frame E: centre of the poker's mounting disk (disk in the x-z plane, rod along +z)",
    )
    s += fixed_xml("panda_ee_joint", "poker_mount", "panda_ee", (0, 0, 0.025))
    s += "</robot>\n"
    open(OUT + "panda_poker.urdf", "w").write(s)


gripper()
poker()
