"""scope_torch.io: bags of the SCOPE authors' layout in and out (rosbags), the estimate command.

Independent references: the simulator's own event (round trip), a bag built here with rosbags'
writer API in the authors' exact topic layout whose signals are hand-computed (frames, signs,
windows, alignment), and SCOPE's estimate on the simulator's event.
"""

import json
import math

import numpy as np
import pytest
import torch

pytest.importorskip("rosbags")

import scope_torch as st  # noqa: E402
from scope_torch.cli import main  # noqa: E402
from scope_torch.io import BagFormatError, franka, read_scope_bag, write_scope_bag  # noqa: E402
from scope_torch.sim.noise import SensorNoise  # noqa: E402

# The authors' config/scope.yaml (github MMintLab/scope), the keys the reader uses, verbatim;
# `object` there points to their .pkl SDFs, which we replace by our objects.
AUTHORS = {
    "arm_1": {
        "arm_id": "panda_1",
        "state_topic": "/combined_panda/panda_1_state_controller/franka_states",
        "gripper_topic": "/combined_panda/panda_1/franka_gripper/joint_states",
        "tf_topic": "/tf_static",
        "base_id": "panda_1_link0",
        "calibration": {"start": 700, "stop": 1300},
    },
    "arm_2": {
        "arm_id": "panda_2",
        "state_topic": "/combined_panda/panda_2_state_controller/franka_states",
        "netft_topic": "/netft/netft_data",
        "tf_topic": "/tf_static",
        "base_id": "panda_2_link0",
        "gripper_width": 0.005,
        "calibration": {"start": 400, "stop": 1200},
    },
    "contact": {"start": 1450, "stop": 1650},
}
# Rounding only: every signal is float64 in the bag and the reader redoes the simulator's
# arithmetic (a few products of unit-norm rotations); 1e-9 is 1e-6 of the finest noise figure
# (0.002 N m) and 1e6 above float64 rounding of N-sized values.
TOL = 1e-9


@pytest.fixture(scope="module")
def sim_events():
    return [st.sim.sample_dual_arm_event(seed=s) for s in (0, 1)]


@pytest.fixture(scope="module")
def objs(sim_events):
    return {"tool": sim_events[0].tool.object, "poker": sim_events[0].poker.object}


def _same_event(a, b, tol=TOL):
    for arm in ("tool", "poker"):
        x, y = getattr(a, arm), getattr(b, arm)
        torch.testing.assert_close(y.T_world_ee, x.T_world_ee, atol=tol, rtol=0)
        torch.testing.assert_close(y.wrench, x.wrench, atol=tol, rtol=0)
        torch.testing.assert_close(y.wrench_cov, x.wrench_cov, atol=tol**2, rtol=1e-9)
        torch.testing.assert_close(y.gripper_width, x.gripper_width, atol=tol, rtol=0)
        torch.testing.assert_close(y.q, x.q, atol=0, rtol=0)  # stored, not computed
        torch.testing.assert_close(y.tau_ext, x.tau_ext, atol=tol, rtol=0)
        torch.testing.assert_close(y.series["wrench"], x.series["wrench"], atol=tol, rtol=0)
        assert y.object is x.object or y.object.name == x.object.name


# ------------------------------------------------------------------------------ round trip
@pytest.mark.parametrize("suffix", [".bag", "_ros2"])
def test_round_trip(tmp_path, sim_events, objs, suffix):
    ev = sim_events[0]
    cfg = write_scope_bag(ev, tmp_path / f"trial{suffix}")
    back = read_scope_bag(tmp_path / f"trial{suffix}", cfg, objects=objs)
    assert back.truth is None  # a recording has none
    _same_event(ev, back)
    # the simulator's Sigma_m is the per-sample variance on the steady window, as the reader's
    var = ev.tool.series["wrench"][: int(ev.tool.series["steady"][1])].var(0)
    torch.testing.assert_close(
        back.tool.wrench_cov.diagonal(), var + SensorNoise().floor_var, rtol=1e-9, atol=0
    )


def test_sequence_of_touches(tmp_path, sim_events, objs):
    cfg = write_scope_bag(sim_events, tmp_path / "two.bag")
    assert isinstance(cfg["contact"], list) and len(cfg["contact"]) == 2
    back = read_scope_bag(tmp_path / "two.bag", cfg, objects=objs)
    assert isinstance(back, list) and len(back) == 2
    for a, b in zip(sim_events, back, strict=True):
        _same_event(a, b)
    assert back[1].info["arms"]["tool"]["t_contact_s"] > back[0].info["arms"]["tool"]["t_contact_s"]


def test_scope_same_estimate(tmp_path, sim_events, objs):
    """Inputs agree to ~1e-15 relative, so SCOPE takes the same resampling decisions (a flip
    would need two particle scores tied within ~1e-12) and its continuous outputs agree to the
    rounding they accumulate: 1e-6 m / rad is far above that and far below any decision's
    effect (a different particle moves the estimate by ~mm)."""
    ev = sim_events[0]
    cfg = write_scope_bag(ev, tmp_path / "t.bag")
    back = read_scope_bag(tmp_path / "t.bag", cfg, objects=objs)
    scope = st.Scope(st.ScopeConfig(n_os=2, n_cs=5))
    r0, r1 = scope.run(ev, seed=3), scope.run(back, seed=3)
    for k in ("poker", "tool"):
        torch.testing.assert_close(r1.estimate_xzt()[k], r0.estimate_xzt()[k], atol=1e-6, rtol=0)
    torch.testing.assert_close(r1.contact_point(), r0.contact_point(), atol=1e-6, rtol=0)


# ------------------------------------------------------------------------------ the authors' layout
def _rot_z(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _T(R, p):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


# A FrankaState of an older franka_ros: only the fields the reader uses. The reader must take
# the definition from the bag, not from its own copy.
OLD_STATE = """\
std_msgs/Header header
float64[7] q
float64[6] K_F_ext_hat_K
float64[6] O_F_ext_hat_K
float64[7] tau_ext_hat_filtered
float64[16] O_T_EE
float64[16] F_T_EE
float64[16] EE_T_K
"""
N = 1700  # state samples per arm: the authors' windows reach 1650
STEP = 1400  # both contacts start here (state index), between calibration and contact windows
DELTA = 0.1  # +-DELTA alternating noise on one axis of each wrench signal
BIAS_K = np.array([0.3, -0.2, 0.1, 0.01, 0.02, -0.03])
BIAS_S = np.array([-0.5, 0.4, 1.2, 0.02, -0.01, 0.005])
# hand-set geometry
T_W_B1 = _T(np.eye(3), [-0.55, 0, 0])
T_W_B2 = _T(_rot_z(180), [0.55, 0, 0])
O_T_EE1 = _T(_rot_z(90), [0.4, 0.1, 0.3])  # not symmetric: a transposed read shows
O_T_EE2 = _T(np.eye(3), [0.5, 0.0, 0.4])
F_T_EE = _T(_rot_z(-45), [0, 0, 0.1034])
EE_T_K1 = _T(np.eye(3), [0, 0, 0.05])  # stiffness frame 5 cm beyond E
T_EE_S2 = _T(_rot_z(90), [0, 0, -0.025])  # sensor frame 25 mm behind E, turned 90 deg


TIP = 0.05  # a Desk EE at a tool tip 5 cm further out along the flange's z than the default


def _authors_bag(path, state_type="franka_msgs/msg/FrankaState", tip=0.0, F_T_EE_rec=None):
    """The authors' layout, hand-set signals. ``tip``: the same event recorded with Desk's EE
    ``tip`` m further out along z on both arms (O_T_EE, F_T_EE and EE_T_K as libfranka then
    reports them; the stiffness frame K stays where it is in space, so K_F_ext_hat_K is the
    same). ``F_T_EE_rec``: write this 4x4 as F_T_EE instead (O_T_EE unchanged)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg(OLD_STATE, "franka_msgs/msg/FrankaState"))
    ts.register(
        get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
    )  # noqa: E501
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    V3, Q = ts.types["geometry_msgs/msg/Vector3"], ts.types["geometry_msgs/msg/Quaternion"]
    t0 = 1_650_000_000 * 10**9

    def hdr(ns, frame=""):
        return Header(seq=0, stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame)

    noise = DELTA * np.where(np.arange(N + 60) % 2 == 0, 1.0, -1.0)
    with Writer(path) as w:
        tf_c = w.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=ts)
        TS = ts.types["geometry_msgs/msg/TransformStamped"]
        Tr = ts.types["geometry_msgs/msg/Transform"]
        tfs = [
            TS(hdr(t0, "world"), "panda_1_link0", Tr(V3(-0.55, 0.0, 0.0), Q(0.0, 0.0, 0.0, 1.0))),
            TS(hdr(t0, "world"), "panda_2_link0", Tr(V3(0.55, 0.0, 0.0), Q(0.0, 0.0, 1.0, 0.0))),
        ]
        w.write(
            tf_c,
            t0,
            ts.serialize_ros1(ts.types["tf2_msgs/msg/TFMessage"](tfs), "tf2_msgs/msg/TFMessage"),
        )  # noqa: E501
        State = ts.types[state_type] if state_type in ts.types else None
        conns = {}
        for arm in (1, 2):
            topic = AUTHORS[f"arm_{arm}"]["state_topic"]
            conns[arm] = w.add_connection(topic, state_type, typestore=ts)
        ft_c = w.add_connection(
            "/netft/netft_data", "geometry_msgs/msg/WrenchStamped", typestore=ts
        )
        g_c = w.add_connection(
            AUTHORS["arm_1"]["gripper_topic"], "sensor_msgs/msg/JointState", typestore=ts
        )  # noqa: E501
        for k in range(N):
            for arm in (1, 2):
                ns = t0 + k * 10**6 + (0 if arm == 1 else 400_000)  # arm 2's clock 0.4 ms later
                if state_type != "franka_msgs/msg/FrankaState":
                    msg = State(data=f"sample {k}")
                    w.write(conns[arm], ns, ts.serialize_ros1(msg, state_type))
                    continue
                # holding arm: the environment pushes the object along +x_K = +x_E with 1 N
                # through K's origin; libfranka reports the robot-on-environment sign
                env_k = np.array([1.0, 0, 0, 0, 0, 0]) if k >= STEP else np.zeros(6)
                k_f = -env_k + BIAS_K
                if arm == 1:
                    k_f = k_f + np.array([noise[k], 0, 0, 0, 0, 0])
                O_T_EE = O_T_EE1 if arm == 1 else O_T_EE2
                EE_T_K = EE_T_K1 if arm == 1 else np.eye(4)
                O_T_K = O_T_EE @ EE_T_K
                F_T_EE_w, O_T_EE_w, EE_T_K_w = F_T_EE, O_T_EE, EE_T_K
                if tip:
                    F_T_EE_w = F_T_EE.copy()
                    F_T_EE_w[2, 3] += tip
                    O_T_EE_w = O_T_EE @ np.linalg.inv(F_T_EE) @ F_T_EE_w  # the same flange pose
                    EE_T_K_w = np.linalg.inv(O_T_EE_w) @ O_T_K  # the same K
                if F_T_EE_rec is not None:
                    F_T_EE_w = F_T_EE_rec
                f_o = O_T_K[:3, :3] @ k_f[:3]  # base axes, moment about the base origin
                m_o = O_T_K[:3, :3] @ k_f[3:] + np.cross(O_T_K[:3, 3], f_o)
                msg = ts.types[state_type](
                    header=hdr(ns),
                    q=np.full(7, 0.1 * arm),
                    K_F_ext_hat_K=k_f,
                    O_F_ext_hat_K=np.concatenate([f_o, m_o]),
                    tau_ext_hat_filtered=np.zeros(7),
                    O_T_EE=O_T_EE_w.T.reshape(16).copy(),  # column-major, as libfranka
                    F_T_EE=F_T_EE_w.T.reshape(16).copy(),
                    EE_T_K=EE_T_K_w.T.reshape(16).copy(),
                )
                w.write(conns[arm], ns, ts.serialize_ros1(msg, state_type))
            if k % 10 == 0:  # gripper at 100 Hz: finger joints 12 mm each
                js = ts.types["sensor_msgs/msg/JointState"](
                    hdr(t0 + k * 10**6),
                    ["panda_finger_joint1", "panda_finger_joint2"],
                    np.array([0.012, 0.012]),
                    np.zeros(2),
                    np.zeros(2),
                )
                w.write(g_c, t0 + k * 10**6, ts.serialize_ros1(js, "sensor_msgs/msg/JointState"))
        # NetFT: 60 samples more than the state, starting 60 ms earlier, stamped 0.3 ms after
        # a state tick: aligning by index instead of stamp would move the contact by 60 samples
        Wr, WS = ts.types["geometry_msgs/msg/Wrench"], ts.types["geometry_msgs/msg/WrenchStamped"]
        for j in range(N + 60):
            ns = t0 + (j - 60) * 10**6 + 300_000
            k = j - 60  # the state index this sample is nearest to (arm 2's: 0.1 ms away)
            w_s = BIAS_S + (np.array([2.0, 0, 0, 0, 0, 0]) if k >= STEP else 0.0)
            w_s = w_s + np.array([0, 0, 0, 0, 0, noise[j]]) * 0.01
            msg = WS(hdr(ns, "ft_sensor"), Wr(V3(*w_s[:3]), V3(*w_s[3:])))
            w.write(ft_c, ns, ts.serialize_ros1(msg, "geometry_msgs/msg/WrenchStamped"))


@pytest.fixture(scope="module")
def authors_bag(tmp_path_factory):
    p = tmp_path_factory.mktemp("authors") / "trial_1.bag"
    _authors_bag(p)
    return p


def _cfg(**arm2):
    cfg = json.loads(json.dumps(AUTHORS))
    cfg["arm_2"]["T_ee_sensor"] = T_EE_S2.tolist()
    cfg["arm_2"].update(arm2)
    return cfg


def test_authors_layout_hand_computed(authors_bag, objs):
    ev = read_scope_bag(authors_bag, _cfg(), objects=objs)
    # poses: T_world_E = T_world_base @ O_T_EE (column-major decoded)
    torch.testing.assert_close(
        ev.tool.T_world_ee, torch.as_tensor(T_W_B1 @ O_T_EE1), atol=1e-12, rtol=0
    )  # noqa: E501
    exp2 = np.eye(4)
    exp2[:3, :3], exp2[:3, 3] = _rot_z(180), [0.55 - 0.5, 0.0, 0.4]
    torch.testing.assert_close(ev.poker.T_world_ee, torch.as_tensor(exp2), atol=1e-12, rtol=0)
    # holding arm: 1 N along +x_E through K = E + 5 cm z: m = (0,0,0.05) x (1,0,0) = (0,0.05,0)
    torch.testing.assert_close(
        ev.tool.wrench,
        torch.tensor([1.0, 0, 0, 0, 0.05, 0], dtype=torch.float64),
        atol=1e-12,
        rtol=0,
    )
    # poker: 2 N along x_S; S is E turned 90 deg about z, 25 mm behind: f_E = (0, 2, 0),
    # m_E = (0, 0, -0.025) x (0, 2, 0) = (0.05, 0, 0); the torque noise averages out
    torch.testing.assert_close(
        ev.poker.wrench,
        torch.tensor([0, 2.0, 0, 0.05, 0, 0], dtype=torch.float64),
        atol=1e-12,
        rtol=0,
    )
    # Sigma_m: the +-DELTA on K's fx is E's fx (sign flipped) and, through the 5 cm lever,
    # E's my; unbiased variance of n alternating +-d is n d^2 / (n - 1)
    n = 600
    v = DELTA**2 * n / (n - 1)
    floor = SensorNoise().floor_var
    exp = torch.tensor([v, 0, 0, 0, 0.05**2 * v, 0], dtype=torch.float64) + floor
    torch.testing.assert_close(ev.tool.wrench_cov.diagonal(), exp, rtol=1e-9, atol=1e-15)
    n2 = 800  # poker's torque noise: 0.01 DELTA on S's mz = E's mz
    exp2 = torch.zeros(6, dtype=torch.float64)
    exp2[5] = (0.01 * DELTA) ** 2 * n2 / (n2 - 1)
    torch.testing.assert_close(ev.poker.wrench_cov.diagonal(), exp2 + floor, rtol=1e-9, atol=1e-15)
    # gripper: 12 + 12 mm from the topic; the poker's fixed 0.005 is the authors' half opening
    assert float(ev.tool.gripper_width) == pytest.approx(0.024)
    assert float(ev.poker.gripper_width) == pytest.approx(0.010)
    assert ev.info["arms"]["poker"]["align_s"] == pytest.approx(1e-4, abs=1e-9)


def test_authors_layout_o_wrench_and_start_sample(authors_bag, objs):
    # O_F_ext_hat_K written about the base origin: the check names that reading, and the
    # reader's "O" path agrees with the K path
    ev_o = read_scope_bag(authors_bag, _cfg(), objects=objs, franka_wrench="O")
    torch.testing.assert_close(
        ev_o.tool.wrench,
        torch.tensor([1.0, 0, 0, 0, 0.05, 0], dtype=torch.float64),
        atol=1e-12,
        rtol=0,
    )
    k_f = np.tile(-np.array([1.0, 0, 0, 0, 0, 0]), (3, 1))
    O_T_K = np.stack([O_T_EE1 @ EE_T_K1] * 3)
    f_o = (O_T_K[:, :3, :3] @ k_f[:, :3, None])[..., 0]
    m_o = np.cross(O_T_K[:, :3, 3], f_o)
    res = franka.moment_reference_check(np.concatenate([f_o, m_o], 1), k_f, O_T_K)
    assert res["force"] < 1e-12 and res["base_origin"] < 1e-12
    assert res["K"] == pytest.approx(np.linalg.norm(np.cross(O_T_K[0, :3, 3], f_o[0])))
    # the authors' single sample at the window start: the +-DELTA noise is in it
    ev_s = read_scope_bag(authors_bag, _cfg(), objects=objs, reduce="start")
    assert float(ev_s.tool.wrench[0]) == pytest.approx(1.0 - DELTA)  # sample 1450 is even: +d
    # Sigma_m of the window mean: white alternating noise has a negative lag-1 correlation,
    # so the effective count is capped at the window length (tau >= 1): var / 200
    ev_m = read_scope_bag(authors_bag, _cfg(), objects=objs, sigma="mean")
    assert float(ev_m.tool.wrench_cov[0, 0]) == pytest.approx(
        DELTA**2 * 600 / 599 / 200 + 1e-8, rel=1e-9
    )


# ------------------------------------------------------------------------------ where E sits
@pytest.fixture(scope="module")
def tip_bag(tmp_path_factory):
    p = tmp_path_factory.mktemp("tip") / "trial_tip.bag"
    _authors_bag(p, tip=TIP)
    return p


def _tip_cfg(**arm1):
    cfg = _cfg()
    cfg["arm_1"].update(arm1)
    return cfg


# the default-EE bag's E poses, by hand: T_world_base @ O_T_EE
EXP_TOOL = _T(_rot_z(90), [-0.55 + 0.4, 0.1, 0.3])
EXP_POKER = _T(_rot_z(180), [0.55 - 0.5, 0.0, 0.4])
# and wrenches in E: tool 1 N along x through K = E + 5 cm z; poker as in the test above
EXP_W_TOOL = [1.0, 0, 0, 0, 0.05, 0]
EXP_W_POKER = [0, 2.0, 0, 0.05, 0, 0]


def _check(ev, T_tool, T_poker, w_tool, w_poker):
    f64 = torch.float64
    torch.testing.assert_close(ev.tool.T_world_ee, torch.tensor(T_tool), atol=1e-12, rtol=0)
    torch.testing.assert_close(ev.poker.T_world_ee, torch.tensor(T_poker), atol=1e-12, rtol=0)
    torch.testing.assert_close(ev.tool.wrench, torch.tensor(w_tool, dtype=f64), atol=1e-12, rtol=0)
    torch.testing.assert_close(
        ev.poker.wrench, torch.tensor(w_poker, dtype=f64), atol=1e-12, rtol=0
    )


def test_desk_ee_at_a_tool_tip(authors_bag, tip_bag, objs):
    """The same event recorded with Desk's EE at a tool tip 5 cm further out (F_T_EE z 0.1534)
    reads back the default-EE bag's E poses and E wrenches: on arm_2 by default (the authors'
    correct_O_T_EE), on arm_1 with F_z_E: 0.1034 or the full F_T_E. The values are the hand-set
    ones of the default-EE bag (rounding of a few 4x4 products: 1e-12)."""
    ref = read_scope_bag(authors_bag, _cfg(), objects=objs)
    _check(ref, EXP_TOOL, EXP_POKER, EXP_W_TOOL, EXP_W_POKER)
    for cfg in (_tip_cfg(F_z_E=0.1034), _tip_cfg(F_T_E=F_T_EE.tolist())):
        ev = read_scope_bag(tip_bag, cfg, objects=objs)
        _check(ev, EXP_TOOL, EXP_POKER, EXP_W_TOOL, EXP_W_POKER)
        # the tool's +-DELTA noise reaches E's my through the same 5 cm lever: the same Sigma_m
        torch.testing.assert_close(ev.tool.wrench_cov, ref.tool.wrench_cov, rtol=1e-9, atol=0)
        assert ev.info["arms"]["poker"]["ee"]["shift_m"] == pytest.approx(TIP, abs=1e-12)
        assert ev.info["arms"]["poker"]["ee"]["F_z_EE_recorded"] == pytest.approx([0.1534] * 2)
    # O_F_ext_hat_K (moment about the base origin) goes through the same new E
    ev_o = read_scope_bag(tip_bag, _tip_cfg(F_z_E=0.1034), objects=objs, franka_wrench="O")
    _check(ev_o, EXP_TOOL, EXP_POKER, EXP_W_TOOL, EXP_W_POKER)
    # read as recorded (F_z_E: null), E is the tool tip, 5 cm further along E's z (= the base
    # z for these poses), and the holding arm's force passes through K = E: no moment
    # (arm_1's default; T_ee_sensor is S in whatever E the config sets, so the poker's numbers
    # stay)
    raw = read_scope_bag(tip_bag, _cfg(F_z_E=None), objects=objs)
    tip_tool = _T(_rot_z(90), [-0.15, 0.1, 0.3 + TIP])
    tip_poker = _T(_rot_z(180), [0.05, 0.0, 0.4 + TIP])
    _check(raw, tip_tool, tip_poker, [1.0, 0, 0, 0, 0, 0], EXP_W_POKER)
    assert raw.info["arms"]["poker"]["ee"] == {"E": "recorded"}


def test_default_ee_changes_nothing(authors_bag, objs):
    """Where Desk kept the default EE (F_T_EE z 0.1034), the authors' re-basing is the identity:
    the same E as reading O_T_EE as recorded, to rounding."""
    ev = read_scope_bag(authors_bag, _cfg(), objects=objs)
    as_rec = read_scope_bag(authors_bag, _cfg(F_z_E=None), objects=objs)
    _same_event(as_rec, ev, tol=1e-12)
    assert ev.info["arms"]["poker"]["ee"]["E"] == "F_z_E"
    assert ev.info["arms"]["poker"]["ee"]["shift_m"] < 1e-12
    assert ev.info["arms"]["tool"]["ee"] == {"E": "recorded"}


def test_recorded_F_T_EE_not_rigid(tmp_path, objs):
    p = tmp_path / "no_f_t_ee.bag"
    _authors_bag(p, F_T_EE_rec=np.zeros((4, 4)))  # a recording that left F_T_EE unset
    with pytest.raises(BagFormatError, match=r"F_T_EE of state message 0 .*arm_2.F_z_E: null"):
        read_scope_bag(p, _cfg(), objects=objs)
    ev = read_scope_bag(p, _cfg(F_z_E=None), objects=objs)  # the recorded EE needs no F_T_EE
    _check(ev, EXP_TOOL, EXP_POKER, EXP_W_TOOL, EXP_W_POKER)


_REFLECT = np.diag([-1.0, 1, 1, 1])
_SCALED = np.diag([2.0, 2, 2, 1])
_ROW = np.eye(4)
_ROW[3, 2] = 1.0
_NAN = np.eye(4)
_NAN[0, 3] = np.nan


@pytest.mark.parametrize(
    "arm, keys, match",
    [
        ("arm_1", {"F_T_E": [[1, 0], [0, 1]]}, r"arm_1.F_T_E must be a 4x4.*shape \(2, 2\)"),
        ("arm_1", {"F_T_E": [["a"] * 4] * 4}, r"arm_1.F_T_E must be a 4x4 matrix of numbers"),
        ("arm_2", {"F_T_E": _NAN.tolist()}, r"arm_2.F_T_E has non-finite"),
        ("arm_2", {"F_T_E": _REFLECT.tolist()}, r"arm_2.F_T_E: .*reflection"),
        ("arm_1", {"F_T_E": _SCALED.tolist()}, r"arm_1.F_T_E: .*not a rotation"),
        ("arm_1", {"F_T_E": _ROW.tolist()}, r"arm_1.F_T_E: the bottom row"),
        ("arm_2", {"F_z_E": "0.1034"}, r"arm_2.F_z_E must be a finite number"),
        ("arm_2", {"F_z_E": float("nan")}, r"arm_2.F_z_E must be a finite number"),
        ("arm_1", {"F_z_E": True}, r"arm_1.F_z_E must be a finite number"),
        ("arm_2", {"F_z_E": 0.1, "F_T_E": np.eye(4).tolist()}, r"arm_2 has both F_T_E and F_z_E"),
    ],
)
def test_bad_ee_keys(authors_bag, objs, arm, keys, match):
    cfg = _cfg()
    cfg[arm].update(keys)
    with pytest.raises(BagFormatError, match=match):
        read_scope_bag(authors_bag, cfg, objects=objs)


def test_col_major_round_trip():
    T = _T(_rot_z(30), [1, 2, 3])
    a = franka.to_col_major(T)
    assert a[12:15].tolist() == [1, 2, 3]  # translation is the 4th column: last 4 entries
    np.testing.assert_array_equal(franka.col_major(a), T)


# ------------------------------------------------------------------------------ bad input
def test_missing_topic(authors_bag, objs):
    with pytest.raises(BagFormatError, match="/netft/other"):
        read_scope_bag(authors_bag, _cfg(netft_topic="/netft/other"), objects=objs)


@pytest.mark.parametrize(
    "where, window, match",
    [
        ("contact", {"start": 1600, "stop": 1800}, r"arm_1 contact window 0 \[1600, 1800\).*1700"),
        ("arm_2", {"start": 1000, "stop": 2000}, r"arm_2 calibration window 0 \[1000, 2000\)"),
        (
            "contact",
            {"start": 100, "stop": 300},
            r"arm_1 contact window 0 \[100, 300\).*no contact",
        ),
        ("contact", {"start": 300, "stop": 100}, r"contact window 0.*start < stop"),
    ],
)
def test_bad_windows(authors_bag, objs, where, window, match):
    cfg = _cfg()
    if where == "contact":
        cfg["contact"] = window
    else:
        cfg[where]["calibration"] = window
    with pytest.raises(BagFormatError, match=match):
        read_scope_bag(authors_bag, cfg, objects=objs)


def test_wrong_message_type(tmp_path, objs):
    p = tmp_path / "wrong.bag"
    _authors_bag(p, state_type="std_msgs/msg/String")
    with pytest.raises(BagFormatError, match=r"franka_states.*std_msgs/msg/String"):
        read_scope_bag(p, _cfg(), objects=objs)


def test_bad_config_and_paths(authors_bag, objs, tmp_path):
    cfg = _cfg()
    del cfg["arm_1"]["state_topic"]
    with pytest.raises(BagFormatError, match="arm_1.state_topic"):
        read_scope_bag(authors_bag, cfg, objects=objs)
    with pytest.raises(BagFormatError, match="arm_2.T_ee_sensor"):
        read_scope_bag(authors_bag, _cfg(T_ee_sensor=[[1, 0], [0, 1]]), objects=objs)
    with pytest.raises(ValueError, match="no object for tool"):
        read_scope_bag(authors_bag, _cfg())
    with pytest.raises(FileNotFoundError, match="bag not found"):
        read_scope_bag(tmp_path / "none.bag", _cfg(), objects=objs)
    with pytest.raises(ValueError, match="reduce"):
        read_scope_bag(authors_bag, _cfg(), objects=objs, reduce="median")


def test_write_needs_series(tmp_path, sim_events):
    ev = sim_events[0]
    bare = st.ContactEvent(
        ev.poker,
        st.ArmMeasurement(
            T_world_ee=ev.tool.T_world_ee,
            wrench=ev.tool.wrench,
            wrench_cov=ev.tool.wrench_cov,
            object=ev.tool.object,
            gripper_width=0.01,
            q=ev.tool.q,
        ),
    )
    with pytest.raises(ValueError, match="tool.series"):
        write_scope_bag(bare, tmp_path / "x.bag")


# ------------------------------------------------------------------------------ CLI
def test_cli_estimate_bag_and_events(tmp_path, sim_events, capsys):
    ev = sim_events[0]
    write_scope_bag(ev, tmp_path / "t.bag", config_out=tmp_path / "t.yaml")
    args = ["--n-os", "1", "--n-cs", "2"]
    rc = main(
        [
            "estimate",
            "--bag",
            str(tmp_path / "t.bag"),
            "--config",
            str(tmp_path / "t.yaml"),
            "--json",
            str(tmp_path / "a.json"),
        ]
        + args
    )
    assert rc == 0
    st.save_events(tmp_path / "t.npz", ev)
    assert (
        main(
            ["estimate", "--events", str(tmp_path / "t.npz"), "--json", str(tmp_path / "b.json")]
            + args
        )
        == 0
    )  # noqa: E501
    a, b = (json.loads((tmp_path / f).read_text()) for f in ("a.json", "b.json"))
    for k in ("poker", "tool"):
        np.testing.assert_allclose(
            a["touches"][0]["estimate_xzt"][k], b["touches"][0]["estimate_xzt"][k], atol=1e-6
        )
    assert "in-hand pose" in capsys.readouterr().out
    assert main(["estimate", "--bag", str(tmp_path / "t.bag")]) == 2  # no --config
