"""Tests for scope_torch.robot (float64 unless stated; the whole file runs in well under 60 s).

The oracle tests load Franka's official Panda description from the ``example-robot-data``
package (in the ``test`` extra) with pinocchio; they fail, not skip, when it is missing.
"""

from __future__ import annotations

import importlib.metadata
import math
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import torch

from scope_torch.robot import (
    IllConditionedWarning,
    JointLimitWarning,
    Robot,
    known_robots,
    load_rig,
    load_robot,
    pose_error,
)

DT = torch.float64


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """These are small batches: intra-op threads only add overhead, and on a shared 2-core
    machine they can slow the IK loop down by 10x or more. Restored after the module."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def panda() -> Robot:
    return load_robot("panda")


@pytest.fixture(scope="module")
def poker() -> Robot:
    return load_robot("panda_poker")


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _inner_q(robot: Robot, n: int, seed: int = 0, margin: float = 0.1) -> torch.Tensor:
    """Random joint vectors at least `margin` inside the limits."""
    u = torch.rand(n, robot.n_joints, generator=_gen(seed), dtype=DT)
    lo, hi = robot.lower + margin, robot.upper - margin
    return lo + u * (hi - lo)


def _official_panda_dir() -> Path:
    """panda_description folder of example-robot-data (test oracle only)."""
    try:
        import example_robot_data  # type: ignore[import-not-found]

        return Path(example_robot_data.getModelPath("panda.urdf")) / "robots" / "panda_description"
    except ImportError:
        pass
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        pytest.fail("example-robot-data is not installed (it is in scope_torch's test extra)")
    for f in dist.files or []:
        if str(f).replace("\\", "/").endswith("panda_description/urdf/panda.urdf"):
            return Path(dist.locate_file(f)).parent.parent
    pytest.fail("example-robot-data is installed but ships no panda_description/urdf/panda.urdf")


# ------------------------------------------------------------------------------------------
# loading and attributes
# ------------------------------------------------------------------------------------------


def test_load_and_attributes(panda: Robot, poker: Robot) -> None:
    assert known_robots() == ["panda", "panda_poker"]
    for r in (panda, poker):
        assert r.n_joints == 7
        assert r.joint_names == [f"panda_joint{i}" for i in range(1, 8)]
        assert r.ee_link == "panda_ee" and r.base_link == "panda_link0"
        assert r.urdf_path.is_file()
        for t in (r.lower, r.upper, r.velocity_limits, r.effort_limits):
            assert t.shape == (7,) and t.dtype == DT
        # official Franka limits
        torch.testing.assert_close(
            r.upper,
            torch.tensor([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973], dtype=DT),
        )
        torch.testing.assert_close(
            r.lower,
            torch.tensor([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973], dtype=DT),
        )
        torch.testing.assert_close(
            r.velocity_limits, torch.tensor([2.175] * 4 + [2.61] * 3, dtype=DT)
        )
        torch.testing.assert_close(r.effort_limits, torch.tensor([87.0] * 4 + [12.0] * 3, dtype=DT))
        assert r.chain.n_joints == 7
    assert panda.name == "panda" and panda.gripper.kind == "parallel"
    assert poker.name == "panda_poker" and poker.gripper.kind == "poker"
    # loading by path (ee_link argument) gives the same kinematics
    by_path = load_robot(panda.urdf_path, ee_link="panda_hand")
    q = _inner_q(panda, 3)
    T_hand = panda.link_poses(q)["panda_hand"]
    torch.testing.assert_close(by_path.forward_kinematics(q), T_hand, atol=1e-14, rtol=0)


def test_batch_shapes_and_dtype(panda: Robot) -> None:
    q = _inner_q(panda, 6).reshape(2, 3, 7)
    assert panda.forward_kinematics(q).shape == (2, 3, 4, 4)
    assert panda.jacobian(q).shape == (2, 3, 6, 7)
    assert panda.jacobian(q, point=torch.zeros(3, dtype=DT)).shape == (2, 3, 6, 7)
    assert panda.forward_kinematics(q[0, 0]).shape == (4, 4)
    assert panda.jacobian(q[0, 0]).shape == (6, 7)
    poses = panda.link_poses(q)
    assert set(poses) >= {f"panda_link{i}" for i in range(9)} | {"panda_hand", "panda_ee"}
    assert all(v.shape == (2, 3, 4, 4) for v in poses.values())
    torch.testing.assert_close(poses["panda_ee"], panda.forward_kinematics(q))
    # a batch of q with one point, one q with a batch of points
    pts = torch.randn(5, 3, generator=_gen(1), dtype=DT) * 0.05
    assert panda.jacobian(q[0, 0], point=pts).shape == (5, 6, 7)
    # lists are read in the robot's dtype; dtype follows tensors
    assert panda.forward_kinematics(q[0, 0].tolist()).dtype == DT
    T32 = panda.forward_kinematics(q.float())
    assert T32.dtype == torch.float32
    torch.testing.assert_close(T32.double(), panda.forward_kinematics(q), atol=2e-6, rtol=0)
    w = torch.tensor(np.linspace(-1, 1, 6))
    assert panda.joint_torques_from_ee_wrench(q, w).shape == (2, 3, 7)
    assert panda.ee_wrench_from_joint_torques(q, torch.ones(7, dtype=DT)).shape == (2, 3, 6)


def test_to_dtype(panda: Robot) -> None:
    r32 = panda.to(dtype=torch.float32)
    assert r32.lower.dtype == torch.float32 and panda.lower.dtype == DT
    assert r32.collision_primitives[0]["T_link_prim"].dtype == torch.float32
    assert r32.chain is not panda.chain
    q = _inner_q(panda, 4)
    torch.testing.assert_close(
        r32.forward_kinematics(q.float()).double(), panda.forward_kinematics(q), atol=2e-6, rtol=0
    )
    J32 = r32.jacobian(q.float())
    assert J32.dtype == torch.float32
    torch.testing.assert_close(J32.double(), panda.jacobian(q), atol=2e-6, rtol=0)
    # the list-input dtype follows the robot
    assert r32.forward_kinematics(q[0].tolist()).dtype == torch.float32


# ------------------------------------------------------------------------------------------
# Jacobian and wrenches
# ------------------------------------------------------------------------------------------


def _vee(S: torch.Tensor) -> torch.Tensor:
    return torch.stack([S[..., 2, 1], S[..., 0, 2], S[..., 1, 0]], dim=-1)


@pytest.mark.parametrize("robot_name", ["panda", "panda_poker"])
@pytest.mark.parametrize("with_point", [False, True])
def test_jacobian_matches_finite_differences(robot_name: str, with_point: bool) -> None:
    robot = load_robot(robot_name)
    q = _inner_q(robot, 8, seed=2)
    point = torch.tensor([0.03, -0.02, 0.05], dtype=DT) if with_point else None
    J = robot.jacobian(q, point=point)
    h = 1e-6
    eye = torch.eye(7, dtype=DT)
    qp = q[:, None, :] + h * eye  # (B, 7, 7): column k perturbed
    qm = q[:, None, :] - h * eye
    Tp, Tm = robot.forward_kinematics(qp), robot.forward_kinematics(qm)
    T = robot.forward_kinematics(q)
    if point is not None:
        ph = torch.cat([point, torch.ones(1, dtype=DT)])
        pos_p, pos_m = (Tp @ ph)[..., :3], (Tm @ ph)[..., :3]
    else:
        pos_p, pos_m = Tp[..., :3, 3], Tm[..., :3, 3]
    Jv_fd = ((pos_p - pos_m) / (2 * h)).transpose(-1, -2)  # (B, 3, 7)
    Rdot = (Tp[..., :3, :3] - Tm[..., :3, :3]) / (2 * h)  # (B, 7, 3, 3)
    Jw_fd = _vee(Rdot @ T[:, None, :3, :3].transpose(-1, -2)).transpose(-1, -2)
    torch.testing.assert_close(J[:, :3], Jv_fd, atol=1e-8, rtol=0)
    torch.testing.assert_close(J[:, 3:], Jw_fd, atol=1e-8, rtol=0)


def test_jacobian_matches_autograd(panda: Robot) -> None:
    q = _inner_q(panda, 1, seed=3)[0]
    Jv = torch.autograd.functional.jacobian(lambda x: panda.forward_kinematics(x)[:3, 3], q)
    torch.testing.assert_close(Jv, panda.jacobian(q)[:3], atol=1e-12, rtol=0)


def _well_conditioned(robot: Robot, n: int, seed: int, max_cond: float = 100.0) -> torch.Tensor:
    q = _inner_q(robot, 4 * n, seed=seed)
    J = robot.jacobian(q)
    s = torch.linalg.svdvals(J)
    return q[(s[:, 0] / s[:, -1]) < max_cond][:n]


def test_wrench_torque_round_trip_and_power(panda: Robot) -> None:
    q = _well_conditioned(panda, 20, seed=4)
    assert len(q) == 20
    w = torch.randn(20, 6, generator=_gen(5), dtype=DT) * torch.tensor([10.0] * 3 + [1.0] * 3)
    tau = panda.joint_torques_from_ee_wrench(q, w)
    with warnings.catch_warnings():
        warnings.simplefilter("error", IllConditionedWarning)
        w_hat = panda.ee_wrench_from_joint_torques(q, tau)
    torch.testing.assert_close(w_hat, w, atol=1e-9, rtol=1e-9)
    # tau -> w -> tau for tau in the range of J^T
    torch.testing.assert_close(panda.joint_torques_from_ee_wrench(q, w_hat), tau, atol=1e-9, rtol=0)
    # power: qdot . tau == twist . wrench (both at the ee origin, base frame)
    qdot = torch.randn(20, 7, generator=_gen(6), dtype=DT)
    T, J = panda.forward_kinematics_and_jacobian(q)
    twist = (J @ qdot[..., None])[..., 0]
    R = T[..., :3, :3]
    w_base = torch.cat([(R @ w[..., :3, None])[..., 0], (R @ w[..., 3:, None])[..., 0]], -1)
    torch.testing.assert_close((qdot * tau).sum(-1), (twist * w_base).sum(-1), atol=1e-10, rtol=0)


def test_wrench_semantics_pure_force(panda: Robot) -> None:
    """A force f at the ee origin along E's z gives tau_i = (z_i x (p_ee - p_i)) . f."""
    q = _inner_q(panda, 3, seed=7)
    f = 5.0
    tau = panda.joint_torques_from_ee_wrench(q, torch.tensor([0, 0, f, 0, 0, 0], dtype=DT))
    poses = panda.link_poses(q)
    T = poses["panda_ee"]
    f_base = T[..., :3, 2] * f
    expected = []
    for i in range(1, 8):
        Ti = poses[f"panda_link{i}"]
        z, p = Ti[..., :3, 2], Ti[..., :3, 3]
        expected.append((torch.cross(z, T[..., :3, 3] - p, dim=-1) * f_base).sum(-1))
    torch.testing.assert_close(tau, torch.stack(expected, -1), atol=1e-12, rtol=0)


def test_wrench_near_singularity_warns_and_stays_bounded(panda: Robot) -> None:
    q = torch.tensor([0.0, 0.0, 0.0, -0.0698, 1.57, -0.0175, 0.0], dtype=DT)
    tau = torch.ones(7, dtype=DT)
    with pytest.warns(IllConditionedWarning, match="condition number"):
        w = panda.ee_wrench_from_joint_torques(q, tau, cond_threshold=100.0)
    assert torch.isfinite(w).all()
    # the damped gain is bounded by 1 / (2 sqrt(damping)) per unit of tau
    assert w.norm() <= tau.norm() / (2 * math.sqrt(1e-6)) + 1e-9
    # no warning at a comfortable configuration with the default threshold
    with warnings.catch_warnings():
        warnings.simplefilter("error", IllConditionedWarning)
        panda.ee_wrench_from_joint_torques(_well_conditioned(panda, 1, seed=8)[0], tau)


# ------------------------------------------------------------------------------------------
# oracles: Franka's official description through pinocchio
# ------------------------------------------------------------------------------------------


def _pin_frame_poses(urdf: Path, frames: list[str], Q: np.ndarray) -> dict[str, np.ndarray]:
    import pinocchio as pin

    model = pin.buildModelFromUrdf(str(urdf))
    data = model.createData()
    out = {f: np.zeros((len(Q), 4, 4)) for f in frames}
    ids = {f: model.getFrameId(f) for f in frames}
    for k, q in enumerate(Q):
        qf = pin.neutral(model)
        qf[:7] = q
        pin.framesForwardKinematics(model, data, qf)
        for f in frames:
            out[f][k] = data.oMf[ids[f]].homogeneous
    return out


def test_flange_fk_matches_official_panda(panda: Robot) -> None:
    official = _official_panda_dir() / "urdf" / "panda.urdf"
    Q = panda.sample_configurations(50, generator=_gen(9))
    ref = _pin_frame_poses(official, ["panda_link8", "panda_hand", "panda_link4"], Q.numpy())
    ours = panda.link_poses(Q)
    for f, T_ref in ref.items():
        dev = np.abs(ours[f].numpy() - T_ref).max()
        # float64 end to end: far below the 1e-6 m / rad asked for
        assert dev < 1e-9, (f, dev)


@pytest.mark.parametrize(
    "robot_name, frames",
    [("panda", ["panda_ee", "panda_hand"]), ("panda_poker", ["panda_ee", "ft_sensor"])],
)
def test_ee_fk_and_jacobian_match_pinocchio_on_our_urdf(robot_name: str, frames: list[str]) -> None:
    import pinocchio as pin

    robot = load_robot(robot_name)
    Q = robot.sample_configurations(30, generator=_gen(10))
    ref = _pin_frame_poses(robot.urdf_path, frames, Q.numpy())
    ours = robot.link_poses(Q)
    for f, T_ref in ref.items():
        assert np.abs(ours[f].numpy() - T_ref).max() < 1e-9, f
    # local-frame Jacobian: tau = J_local^T w_local is what joint_torques_from_ee_wrench does
    model = pin.buildModelFromUrdf(str(robot.urdf_path))
    data = model.createData()
    fid = model.getFrameId("panda_ee")
    w = np.array([3.0, -2.0, 5.0, 0.3, 0.1, -0.2])
    tau = robot.joint_torques_from_ee_wrench(Q, torch.tensor(w)).numpy()
    for k, q in enumerate(Q.numpy()):
        qf = pin.neutral(model)
        qf[:7] = q
        J_local = pin.computeFrameJacobian(model, data, qf, fid, pin.ReferenceFrame.LOCAL)[:, :7]
        np.testing.assert_allclose(tau[k], J_local.T @ w, atol=1e-10)


def _inertials(urdf: Path) -> dict[str, tuple[float, np.ndarray, np.ndarray]]:
    out = {}
    for link in ET.parse(urdf).getroot().findall("link"):
        el = link.find("inertial")
        if el is None:
            continue
        m = float(el.find("mass").get("value"))
        o = el.find("origin")
        com = np.array([float(x) for x in o.get("xyz").split()]) if o is not None else np.zeros(3)
        i = el.find("inertia").attrib
        inertia = np.array(
            [float(i[k]) for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")], dtype=np.float64
        )
        out[link.get("name")] = (m, com, inertia)
    return out


def test_inertials_match_official(panda: Robot, poker: Robot) -> None:
    ref = _inertials(_official_panda_dir() / "urdf" / "panda.urdf")
    ours = _inertials(panda.urdf_path)
    ours_poker = _inertials(poker.urdf_path)
    for link in [f"panda_link{i}" for i in range(8)] + ["panda_hand"]:
        m, com, inertia = ours[link]
        m_ref, com_ref, inertia_ref = ref[link]
        assert m == pytest.approx(m_ref, abs=1e-12), link
        np.testing.assert_allclose(com, com_ref, atol=1e-12, err_msg=link)
        np.testing.assert_allclose(inertia, inertia_ref, atol=1e-12, err_msg=link)
        if link != "panda_hand":  # the poking arm has the same arm
            np.testing.assert_allclose(ours_poker[link][2], inertia_ref, atol=1e-12)
    # custom fingers: same mass as Franka's, inertia computed from their own geometry
    for side in ("left", "right"):
        m, _, inertia = ours[f"panda_{side}finger"]
        m_ref, _, inertia_ref = ref[f"panda_{side}finger"]
        assert m == pytest.approx(m_ref)
        diag, diag_ref = inertia[[0, 3, 5]], inertia_ref[[0, 3, 5]]
        assert np.all(diag > 0) and np.all(diag < 3 * diag_ref.max())
    # poking arm: ATI Gamma-like sensor ~0.25 kg and a light mount, no hand
    assert ours_poker["ft_sensor_body"][0] == pytest.approx(0.255)
    assert "panda_hand" not in ours_poker
    total_tool = sum(v[0] for k, v in ours_poker.items() if not k.startswith("panda_link"))
    assert 0.25 < total_tool < 0.35


def test_collision_primitives_cover_official_meshes(panda: Robot) -> None:
    import trimesh

    meshes = _official_panda_dir() / "meshes" / "collision"
    by_link: dict[str, list[dict]] = {}
    for p in panda.collision_primitives:
        by_link.setdefault(p["link"], []).append(p)
    for i, name in [(i, f"panda_link{i}") for i in range(8)] + [(None, "panda_hand")]:
        mesh = trimesh.load(meshes / (f"link{i}.stl" if i is not None else "hand.stl"))
        pts = torch.tensor(np.asarray(mesh.vertices), dtype=DT)
        d = torch.stack([_primitive_sdf(p, pts) for p in by_link[name]]).amin(0)
        assert d.max() < 0.003, (name, float(d.max()))  # no vertex more than 3 mm outside


def _primitive_sdf(p: dict, pts: torch.Tensor) -> torch.Tensor:
    T = p["T_link_prim"]
    x = (pts - T[:3, 3]) @ T[:3, :3]  # points in the primitive frame
    par = p["params"]
    if p["type"] == "capsule":
        z = x[:, 2].clamp(-par["length"] / 2, par["length"] / 2)
        return (x - torch.stack([0 * z, 0 * z, z], -1)).norm(dim=-1) - par["radius"]
    if p["type"] == "cylinder":
        dr = x[:, :2].norm(dim=-1) - par["radius"]
        dz = x[:, 2].abs() - par["length"] / 2
        return torch.maximum(dr, dz)
    if p["type"] == "box":
        return (x.abs() - torch.tensor(par["size"], dtype=x.dtype) / 2).amax(-1)
    return x.norm(dim=-1) - par["radius"]


# ------------------------------------------------------------------------------------------
# geometry of the end effectors
# ------------------------------------------------------------------------------------------


def test_collision_primitives_structure(panda: Robot, poker: Robot) -> None:
    q = _inner_q(panda, 2)
    for r in (panda, poker):
        poses = r.link_poses(q, width=0.03)
        assert r.collision_primitives
        for p in r.collision_primitives:
            assert p["type"] in {"capsule", "cylinder", "box", "sphere"}
            assert p["link"] in poses
            T = p["T_link_prim"]
            assert T.shape == (4, 4) and T.dtype == DT
            torch.testing.assert_close(T[:3, :3] @ T[:3, :3].T, torch.eye(3, dtype=DT))
    kinds = {(p["link"], p["type"]) for p in panda.collision_primitives}
    assert {(f"panda_link{i}", "capsule") for i in range(1, 8)} <= kinds
    assert ("panda_hand", "box") in kinds and ("panda_leftfinger", "box") in kinds
    assert not any(p["type"] == "sphere" for p in panda.collision_primitives)  # merged
    assert {p["link"] for p in poker.collision_primitives} >= {"ft_sensor_body", "poker_mount"}


def test_finger_pads_and_ee_frame(panda: Robot) -> None:
    width = 0.03
    pads = panda.finger_pad_points(width)
    assert pads.shape == (2, 100, 3) and pads.dtype == DT
    torch.testing.assert_close(pads[0, :, 1], torch.full((100,), -width / 2, dtype=DT))
    torch.testing.assert_close(pads[1, :, 1], torch.full((100,), width / 2, dtype=DT))
    assert pads[..., [0, 2]].abs().max() < 0.009
    torch.testing.assert_close(pads[..., [0, 2]].mean(1), torch.zeros(2, 2, dtype=DT))
    assert panda.finger_pad_points(torch.tensor([0.01, 0.02, 0.04])).shape == (3, 2, 100, 3)
    assert panda.finger_pad_points(width, n=4).shape == (2, 16, 3)
    # the URDF's pad boxes have their inner faces on those planes, centred at E's origin
    q = _inner_q(panda, 3)
    poses = panda.link_poses(q, width=width)
    T_ee_inv = torch.linalg.inv(poses["panda_ee"])
    for side, sign in (("left", 1.0), ("right", -1.0)):
        pad = [
            p
            for p in panda.collision_primitives
            if p["link"] == f"panda_{side}finger"
            and p["params"]["size"][0] == 0.018
            and p["params"]["size"][2] == 0.018
        ]
        assert len(pad) == 1
        T_ee_pad = T_ee_inv @ poses[f"panda_{side}finger"] @ pad[0]["T_link_prim"]
        face = T_ee_pad[..., :3, 3] - sign * T_ee_pad[..., :3, 1] * pad[0]["params"]["size"][1] / 2
        torch.testing.assert_close(
            face,
            torch.tensor([0.0, sign * width / 2, 0.0], dtype=DT).expand(3, 3),
            atol=1e-12,
            rtol=0,
        )
    # E: 0.1034 m along the hand's z, same orientation
    T_hand_ee = torch.linalg.inv(poses["panda_hand"]) @ poses["panda_ee"]
    expected = torch.eye(4, dtype=DT)
    expected[2, 3] = 0.1034
    torch.testing.assert_close(T_hand_ee, expected.expand(3, 4, 4), atol=1e-12, rtol=0)


def test_poker_frames_and_disk_points(poker: Robot) -> None:
    q = _inner_q(poker, 2)
    poses = poker.link_poses(q)
    T_flange_ft = torch.linalg.inv(poses["panda_link8"]) @ poses["ft_sensor"]
    T_ft_ee = torch.linalg.inv(poses["ft_sensor"]) @ poses["panda_ee"]
    torch.testing.assert_close(T_flange_ft[..., 2, 3], torch.full((2,), 0.0333, dtype=DT))
    torch.testing.assert_close(T_ft_ee[..., :3, :3], torch.eye(3, dtype=DT).expand(2, 3, 3))
    torch.testing.assert_close(T_ft_ee[..., 2, 3], torch.full((2,), 0.025, dtype=DT))
    pts = poker.finger_pad_points()
    assert pts.shape == (2, 100, 3)
    r = pts[..., [0, 2]].norm(dim=-1)
    assert r.max() <= poker.gripper.disk_radius
    torch.testing.assert_close(
        pts[1, :, 1], torch.full((100,), poker.gripper.disk_thickness / 2, dtype=DT)
    )


# ------------------------------------------------------------------------------------------
# inverse kinematics
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("robot_name", ["panda", "panda_poker"])
def test_ik_recovers_random_reachable_targets(robot_name: str) -> None:
    robot = load_robot(robot_name)
    q_true = robot.sample_configurations(100, generator=_gen(11))
    T = robot.forward_kinematics(q_true)
    q, ok = robot.inverse_kinematics(T, generator=_gen(12))
    assert q.shape == (100, 7) and ok.shape == (100,) and ok.dtype == torch.bool
    assert ok.float().mean() >= 0.95, float(ok.float().mean())
    err = pose_error(T, robot.forward_kinematics(q)).abs().amax(-1)
    assert err[ok].max() < 1e-6
    assert ((q >= robot.lower) & (q <= robot.upper)).all()


def test_ik_batch_shape_seed_and_reproducibility(panda: Robot) -> None:
    q_true = _inner_q(panda, 6, seed=13).reshape(2, 3, 7)
    T = panda.forward_kinematics(q_true)
    # seeded next to the answer: converges without restarts, to a nearby joint vector (the
    # arm is redundant: not necessarily q_true itself)
    q, ok = panda.inverse_kinematics(T, q0=q_true + 0.05, n_restarts=0)
    assert q.shape == (2, 3, 7) and ok.shape == (2, 3) and ok.all()
    assert pose_error(T, panda.forward_kinematics(q)).abs().max() < 1e-6
    assert (q - q_true).abs().max() < 0.2
    q1, _ = panda.inverse_kinematics(T, generator=_gen(1))
    q2, _ = panda.inverse_kinematics(T, generator=_gen(1))
    assert torch.equal(q1, q2)
    # an unreachable target is reported as not converged, q stays within limits
    far = T[0, 0].clone()
    far[:3, 3] = torch.tensor([2.0, 0.0, 0.5], dtype=DT)
    qf, okf = panda.inverse_kinematics(far, n_restarts=2, max_iter=30)
    assert not okf and qf.shape == (7,)
    assert ((qf >= panda.lower) & (qf <= panda.upper)).all()


def _fast_or_skip():
    from scope_torch import fast

    if not fast.available():
        pytest.skip(f"scope_torch.fast kernels unavailable ({fast.build_info()['error']})")
    return fast


@pytest.mark.parametrize("robot_name", ["panda", "panda_poker"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_fused_fk_and_jacobian_match_pytorch_kinematics(robot_name: str, dtype) -> None:
    """The IK kernel's chain (offsets and axes read from the pytorch-kinematics chain) gives
    its pose and geometric Jacobian at random joints, to rounding (the same products in
    another order: ~1e-15 in float64, ~1e-6 in float32 for entries of size ~1)."""
    fast = _fast_or_skip()
    from scope_torch.robot import ik

    robot = load_robot(robot_name).to(dtype)
    q = robot.sample_configurations(200, generator=_gen(21)).to(dtype)
    T, J = fast.call("serial_fk_jac", q, *ik._chain_arrays(robot, dtype))
    T0, J0 = robot._fk_jac_flat(q)
    tol = 1e-12 if dtype == torch.float64 else 2e-5
    torch.testing.assert_close(T, T0, atol=tol, rtol=0)
    torch.testing.assert_close(J, J0, atol=tol, rtol=0)


@pytest.mark.parametrize("robot_name", ["panda", "panda_poker"])
def test_fused_ik_iterations_match_the_eager_loop(robot_name: str, monkeypatch) -> None:
    """The kernel runs the eager loop's iterations (same step, damping, step cap, clamping and
    stop rule): from the same starts, the same rows converge, to the same joints within 1e-9
    (each step is the same map up to ~1e-16 rounding, and the converged rows contract onto
    the solution), and rows that do not converge end at the same joints too; the kernel
    really ran (a spy on fast.call) and did not on the eager side."""
    fast = _fast_or_skip()
    from scope_torch.robot import ik

    robot = load_robot(robot_name)
    g = _gen(22)
    q_t = robot.sample_configurations(300, generator=g)
    T = robot.forward_kinematics(q_t)
    T[250:, 0, 3] += 2.0  # 50 targets 2 m further out, out of reach: they stop at max_iter
    q0 = (q_t + 0.4 * torch.randn(300, 7, generator=g, dtype=DT)).clamp(robot.lower, robot.upper)
    calls = []
    real = fast.call
    monkeypatch.setattr(fast, "call", lambda name, *a: calls.append(name) or real(name, *a))
    with fast.use_fast(True):
        q_k, ok_k = robot.inverse_kinematics(T, q0=q0, n_restarts=0, max_iter=60)
    assert calls == ["dls_ik"]
    with fast.use_fast(False):
        q_e, ok_e = robot.inverse_kinematics(T, q0=q0, n_restarts=0, max_iter=60)
    assert calls == ["dls_ik"]
    assert torch.equal(ok_k, ok_e) and 150 < int(ok_k.sum()) < 250
    assert not bool(ok_k[250:].any())
    torch.testing.assert_close(q_k, q_e, atol=1e-9, rtol=0)
    assert ((q_k >= robot.lower) & (q_k <= robot.upper)).all()
    err = pose_error(T, robot.forward_kinematics(q_k)).abs().amax(-1)
    assert float(err[ok_k].max()) < 1e-8
    # with random restarts (the same generator stream on both sides)
    with fast.use_fast(True):
        a = robot.inverse_kinematics(T[:40], generator=_gen(5), n_restarts=4, max_iter=40)
    with fast.use_fast(False):
        b = robot.inverse_kinematics(T[:40], generator=_gen(5), n_restarts=4, max_iter=40)
    assert torch.equal(a[1], b[1])
    torch.testing.assert_close(a[0], b[0], atol=1e-9, rtol=0)
    assert ik._chain_arrays(robot, DT) is ik._chain_arrays(robot, DT)  # cached per chain


# ------------------------------------------------------------------------------------------
# rig
# ------------------------------------------------------------------------------------------


def test_rig() -> None:
    rig = load_rig()
    assert set(rig.arms) == {"tool", "poker"}
    tool, poker = rig.arms["tool"], rig.arms["poker"]
    assert tool.robot.name == "panda" and poker.robot.name == "panda_poker"
    robot, T_wb, q_home = tool  # unpacks as a tuple
    assert T_wb.shape == (4, 4) and q_home.shape == (7,)
    # bases 1.0-1.2 m apart, the poker's turned 180 deg about z
    d = (poker.T_world_base[:3, 3] - tool.T_world_base[:3, 3]).norm()
    assert 1.0 <= d <= 1.2
    R_rel = tool.T_world_base[:3, :3].T @ poker.T_world_base[:3, :3]
    torch.testing.assert_close(R_rel, torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=DT)))
    mp = rig.meeting_point
    table_top = rig.table.top_height
    assert 0.3 <= float(mp[2]) - table_top <= 0.4
    z_axes = {}
    for name, (r, T_wb, qh) in rig.arms.items():
        assert ((qh >= r.lower) & (qh <= r.upper)).all(), name
        horiz = (mp[:2] - T_wb[:2, 3]).norm()
        assert 0.5 <= horiz <= 0.6, name
        T_we = rig.T_world_ee(name, qh)
        assert (T_we[:3, 3] - mp).norm() < 0.1, name  # hands in front of the robots, near mp
        assert T_we[2, 3] > table_top + 0.2
        z_axes[name] = T_we[:3, 2]
        # the hands can reach the meeting point itself, from q_home
        T_target = T_we.clone()
        T_target[:3, 3] = mp
        T_base_target = torch.linalg.inv(T_wb) @ T_target
        q, ok = r.inverse_kinematics(T_base_target, q0=qh, n_restarts=0)
        assert ok, name
    # roughly facing each other: approach axes point towards each other
    assert float(z_axes["tool"] @ z_axes["poker"]) < -0.2
    assert float(z_axes["tool"][0]) > 0.5 and float(z_axes["poker"][0]) < -0.5
    # the table holds both bases
    half = rig.table.size / 2
    for arm in rig.arms.values():
        p = arm.T_world_base[:3, 3] - rig.table.T_world_table[:3, 3]
        assert (p[:2].abs() < half[:2]).all()


def test_rig_workspace_around_meeting_point() -> None:
    """Poses within +-5 cm and +-15 deg of the home poses are reachable from q_home."""
    rig = load_rig()
    g = _gen(14)
    for name, (r, _, qh) in rig.arms.items():
        T0 = r.forward_kinematics(qh)
        n = 50
        dp = (torch.rand(n, 3, generator=g, dtype=DT) * 2 - 1) * 0.05
        rv = (torch.rand(n, 3, generator=g, dtype=DT) * 2 - 1) * math.radians(15)
        ang = rv.norm(dim=-1, keepdim=True)
        K = torch.zeros(n, 3, 3, dtype=DT)
        k = rv / ang
        K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
        K = K - K.transpose(-1, -2)
        Rm = (
            torch.eye(3, dtype=DT)
            + torch.sin(ang)[..., None] * K
            + (1 - torch.cos(ang))[..., None] * K @ K
        )
        T = T0.expand(n, 4, 4).clone()
        T[:, :3, :3] = T0[:3, :3] @ Rm
        T[:, :3, 3] = T0[:3, 3] + dp
        _, ok = r.inverse_kinematics(T, q0=qh, n_restarts=0)
        assert ok.all(), (name, float(ok.float().mean()))


# ------------------------------------------------------------------------------------------
# bad inputs
# ------------------------------------------------------------------------------------------


def test_bad_inputs(panda: Robot, tmp_path: Path) -> None:
    q = _inner_q(panda, 2)
    with pytest.raises(ValueError, match=r"q must have shape \(\.\.\., 7\)"):
        panda.forward_kinematics(torch.zeros(2, 6, dtype=DT))
    with pytest.raises(ValueError, match="q must have shape"):
        panda.jacobian(torch.tensor(0.0, dtype=DT))
    bad = q.clone()
    bad[1, 3] = float("nan")
    with pytest.raises(ValueError, match="q contains NaN or inf"):
        panda.forward_kinematics(bad)
    bad[1, 3] = float("inf")
    with pytest.raises(ValueError, match="q contains NaN or inf"):
        panda.jacobian(bad)
    tau = torch.ones(2, 7, dtype=DT)
    tau[0, 0] = float("nan")
    with pytest.raises(ValueError, match="tau_ext contains NaN or inf"):
        panda.ee_wrench_from_joint_torques(q, tau)
    with pytest.raises(ValueError, match=r"tau_ext must have shape \(\.\.\., 7\)"):
        panda.ee_wrench_from_joint_torques(q, torch.ones(2, 6, dtype=DT))
    w = torch.ones(2, 6, dtype=DT)
    w[1, 5] = float("inf")
    with pytest.raises(ValueError, match="w contains NaN or inf"):
        panda.joint_torques_from_ee_wrench(q, w)
    with pytest.raises(ValueError, match=r"w must have shape \(\.\.\., 6\)"):
        panda.joint_torques_from_ee_wrench(q, torch.ones(7, dtype=DT))
    with pytest.raises(ValueError, match="dtype"):
        panda.joint_torques_from_ee_wrench(q, torch.ones(6, dtype=torch.float32))
    with pytest.raises(ValueError, match=r"point must have shape \(\.\.\., 3\)"):
        panda.jacobian(q, point=torch.zeros(2, dtype=DT))
    with pytest.raises(ValueError, match=r"T_target must have shape \(\.\.\., 4, 4\)"):
        panda.inverse_kinematics(torch.eye(3, dtype=DT))
    with pytest.raises(ValueError, match="width"):
        panda.finger_pad_points()
    with pytest.raises(ValueError, match="width"):
        panda.finger_pad_points(-0.01)
    # out of limits: a warning naming the joint, and numbers all the same
    out = q.clone()
    out[0, 3] = 0.05  # joint 4 upper limit is -0.0698
    with pytest.warns(JointLimitWarning, match="panda_joint4"):
        T = panda.forward_kinematics(out)
    assert torch.isfinite(T).all()
    with warnings.catch_warnings():
        warnings.simplefilter("error", JointLimitWarning)
        panda.forward_kinematics(q)
        panda.forward_kinematics(panda.upper)  # exactly at the limits is fine
    # loading
    with pytest.raises(ValueError, match="panda_poker"):
        load_robot("ur5")
    with pytest.raises(FileNotFoundError):
        load_robot(tmp_path / "missing.urdf")
    with pytest.raises(FileNotFoundError):
        load_robot(str(tmp_path / "missing.urdf"))
    with pytest.raises(ValueError, match="ee_link"):
        load_robot("panda", ee_link="no_such_link")
    with pytest.raises(FileNotFoundError):
        load_rig(tmp_path / "rig.json")


# ------------------------------------------------------------------------------------------
# one model: point Jacobians, owned dynamics and surfaces, joint checks, import paths
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("link", ["panda_link3", "panda_link7", "panda_leftfinger", "panda_ee"])
def test_point_jacobian_matches_finite_differences(panda: Robot, link: str) -> None:
    """Robot.point_jacobian of a point fixed to a link against central differences of the
    point's position from link_poses (a separate code path: pytorch-kinematics FK). Step 1e-6
    rad: truncation ~1e-13 m, rounding ~1e-10 relative: tolerance 1e-8."""
    q = _inner_q(panda, 3, seed=4)
    pt = torch.tensor([[0.02, -0.03, 0.05], [0.0, 0.01, -0.02], [0.03, 0.0, 0.0]], dtype=DT)
    J = panda.point_jacobian(q, link, pt)
    assert J.shape == (3, 3, 7)

    def x(qq: torch.Tensor) -> torch.Tensor:
        T = panda.link_poses(qq, width=0.08)[link]
        return (T[..., :3, :3] @ pt[..., None])[..., 0] + T[..., :3, 3]

    eps = 1e-6
    eye = torch.eye(7, dtype=DT)
    fd = torch.stack(
        [(x(q + eps * eye[k]) - x(q - eps * eye[k])) / (2 * eps) for k in range(7)], -1
    )
    torch.testing.assert_close(J, fd, atol=1e-8, rtol=0)
    if link == "panda_ee":  # the ee rows of jacobian(q, point) are the same matrix
        torch.testing.assert_close(J, panda.jacobian(q, point=pt)[..., :3, :], atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="unknown link 'nope'"):
        panda.point_jacobian(q, "nope", pt)


def test_robot_owns_its_dynamics_and_surfaces(panda: Robot) -> None:
    """One dynamics model per (gripper width, gravity) and one surface per (spacing, width),
    kept on the robot and shared by its .to() copies; both read the robot's one URDF parse."""
    from scope_torch.robot import RigidBodyDynamics, dynamics_model

    d = panda.dynamics()
    assert isinstance(d, RigidBodyDynamics) and d is panda.dynamics(None) is dynamics_model(panda)
    assert panda.dynamics(0.02) is not d and panda.dynamics(0.02) is panda.dynamics(0.02)
    r32 = panda.to(torch.float32)
    assert r32.dynamics() is d and r32.surface() is panda.surface()
    assert panda.urdf.joint("panda_joint4").upper == float(panda.upper[3])
    T = panda.urdf.joint("panda_joint2").T_origin
    assert np.array_equal(d.T_pre[1].numpy(), T)  # body 0 -> joint 2 is the URDF origin


def test_joint_tensor(panda: Robot) -> None:
    q = panda.joint_tensor([0.0] * 7, check_limits=False)
    assert q.dtype == DT and q.shape == (7,)
    q32 = panda.joint_tensor(np.zeros((2, 7), dtype=np.float32), check_limits=False)
    assert q32.dtype == torch.float32
    with pytest.raises(ValueError, match=r"q0 must have shape \(\.\.\., 7\)"):
        panda.joint_tensor(torch.zeros(6), "q0")
    with pytest.raises(ValueError, match="q contains NaN"):
        panda.joint_tensor(torch.full((7,), float("nan")))
    with pytest.warns(JointLimitWarning, match="panda_joint4"):
        panda.joint_tensor(torch.zeros(7, dtype=DT))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        panda.joint_tensor(torch.zeros(7, dtype=DT), check_limits=False)


def test_import_is_light() -> None:
    """``import scope_torch`` loads neither pytorch-kinematics nor yourdfpy (each is imported
    on the first robot); the robot package exports its public names."""
    import subprocess
    import sys

    code = (
        "import sys, scope_torch, scope_torch.robot, scope_torch.observer;"
        "print('pytorch_kinematics' in sys.modules, 'yourdfpy' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
    import scope_torch.robot as R
    from scope_torch.robot import surfaces

    assert R.RobotSurface is surfaces.RobotSurface and R.robot_surface is surfaces.robot_surface
    for name in ("Robot", "load_robot", "Rig", "RigArm", "Table", "load_rig", "GripperSpec"):
        assert hasattr(R, name)
    assert not hasattr(R.kinematics, "_blockdiag_rot") and not hasattr(R.kinematics, "_skew")
