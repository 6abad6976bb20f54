"""Recorded robot data in: ROS1/ROS2 bags of two Franka arms in the SCOPE authors' layout.

:func:`read_scope_bag` turns a bag and the authors' ``scope.yaml`` into :class:`ContactEvent`s;
:func:`write_scope_bag` writes simulated events as such bags. Both use the pure-Python
``rosbags`` package (``pip install -e ".[ros]"``), imported only when called.

The layout (the authors' ``config/scope.yaml``, github MMintLab/scope; extensions marked *):

* ``arm_1``: the holding arm (our ``tool``); ``arm_2``: the poking arm with the wrist F/T
  sensor (our ``poker``). Per arm: ``arm_id``; ``state_topic`` (franka_msgs/FrankaState at
  1 kHz); ``gripper_topic`` (sensor_msgs/JointState, the two finger joints) or a fixed
  ``gripper_width``; ``netft_topic`` (geometry_msgs/WrenchStamped; the arm's wrench then comes
  from it, else from the Franka estimate); ``tf_topic`` (``/tf_static``, a chain world ->
  ``<arm_id>_link0``, or ``base_id``); ``calibration: {start, stop}`` (one window, or* a list
  of them, one per touch); ``contact: {start, stop}`` at the top level (or per arm*), or* a list
  of windows, one per touch.
* Windows are ``[start, stop)`` indices into that arm's state messages sorted by header stamp
  (the authors index each arm's own 1 kHz state arrays).
* where E sits on the flange (which frame ``T_world_ee`` and the wrench are in): the recorded
  EE (``O_T_EE``, Desk's EE) is moved to another frame on the flange with
  ``O_T_E = O_T_EE @ inv(F_T_EE) @ F_T_E``. *``F_z_E`` (m): ``F_T_E`` = the recorded
  ``F_T_EE`` with its z translation set to this (rotation, x, y kept), the authors'
  ``correct_O_T_EE``; ``null``: E is the recorded EE. *``F_T_E``: 4x4 (row-major nested list),
  E in the flange frame outright (not with ``F_z_E``). Defaults, as the authors' reader: arm_2
  (the Net F/T arm) ``F_z_E: 0.1034`` (the Franka Hand's default EE, at the poker's disk
  centre), arm_1 ``F_z_E: null``. Where Desk kept the default EE, 0.1034 m, this changes
  nothing.
* *``T_ee_sensor``: 4x4, the F/T sensor's measurement frame in E (the E above; default
  identity: the authors use the NetFT wrench as if measured in E, about E's origin);
  *``netft_sign`` (default +1: the reading is the load on the sensor's tool side, i.e. on the
  poker, as the authors use it).
* *``object: {name: ...}`` or ``{mesh: ...}``: our object for the arm (the authors'
  ``sdf_path`` .pkl files are not ours); the ``objects`` argument takes precedence.

Signals and frames (see :mod:`scope_torch.io.franka` for libfranka's conventions and sources):

* pose: ``T_world_E = T_world_O @ O_T_EE [@ inv(F_T_EE) @ F_T_E]`` (``O_T_EE``, ``F_T_EE``
  column-major in the bag; ``F_T_E`` row-major in the config).
* Franka wrench: ``-K_F_ext_hat_K`` (libfranka: robot-on-environment positive) carried from K to
  E with ``E_T_K = inv(O_T_E) @ O_T_EE @ EE_T_K`` (moment shifted by ``p x f``; K is given
  relative to the recorded EE, so it stays put when E moves): the load the environment applies
  to the held object, in E, about E's origin. ``franka_wrench="O"`` uses ``-O_F_ext_hat_K``
  instead, with its moment read as taken about the base origin (see
  ``moment_reference_check``).
* NetFT wrench: ``netft_sign * w_S`` carried from the sensor frame S to E with ``T_ee_sensor``;
  its samples are aligned to the arm's state stamps by nearest header stamp (as the authors;
  with the NetFT at 1 kHz or faster the mismatch is below one sample), and so is the gripper.
* gripper width: ``|q_finger1| + |q_finger2|`` (the full opening, as in our
  ``ArmMeasurement.gripper_width``); the authors' fixed ``gripper_width`` is their per-finger
  half opening (they place the fingers at +-gripper_width), so we double it.
* calibration (the paper): bias = the calibration window's mean, per axis; Sigma_m =
  diag(per-axis variance of one sample, unbiased) + a floor (``SensorNoise`` defaults). The
  authors' code stores ``scipy.stats.norm.fit``'s scale, a standard deviation, where the paper
  says variance; we follow the paper.
* event wrench: ``reduce="mean"`` (default) the bias-corrected contact window's mean, the pose at
  the window's centre sample; ``reduce="start"`` the one sample at the window's start, as the
  authors' estimator. Sigma_m stays the covariance of one sample (the paper) unless
  ``sigma="mean"``: then it is divided by the window's effective sample count (the window length
  over the integrated autocorrelation time fitted on the calibration window), the covariance of
  a mean of correlated samples; see docs/data_format.md for what that does.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..events import ArmMeasurement, ContactEvent
from . import franka as fr

__all__ = ["read_scope_bag", "write_scope_bag", "load_config", "BagFormatError", "ARMS"]

# our arm name for each of the authors' arm keys
ARMS = {"arm_1": "tool", "arm_2": "poker"}
STATE_TYPE = "franka_msgs/msg/FrankaState"
TYPES = {
    "state_topic": STATE_TYPE,
    "gripper_topic": "sensor_msgs/msg/JointState",
    "netft_topic": "geometry_msgs/msg/WrenchStamped",
    "tf_topic": "tf2_msgs/msg/TFMessage",
}
INSTALL_HINT = 'reading and writing bags needs the rosbags package: pip install -e ".[ros]"'

# where E sits on the flange when the config does not say (F_z_E; None: the recorded EE): the
# authors' reader re-bases the Net F/T arm's EE to the Franka Hand's default (correct_O_T_EE)
# and takes the holding arm's as recorded
DEFAULT_F_Z_E: dict[str, float | None] = {"arm_1": None, "arm_2": fr.HAND_EE_Z}
# how far from a rigid transform a config or recorded 4x4 may be (R^T R - I, det R - 1, bottom
# row): float64 products are ~1e-15 off; 1e-6 admits a rotation written with 7 decimals
RIGID_TOL = 1e-6

# the authors' topic layout (config/scope.yaml), without their windows and object files
DEFAULT_LAYOUT: dict[str, Any] = {
    "arm_1": {
        "arm_id": "panda_1",
        "state_topic": "/combined_panda/panda_1_state_controller/franka_states",
        "gripper_topic": "/combined_panda/panda_1/franka_gripper/joint_states",
        "tf_topic": "/tf_static",
        "base_id": "panda_1_link0",
    },
    "arm_2": {
        "arm_id": "panda_2",
        "state_topic": "/combined_panda/panda_2_state_controller/franka_states",
        "netft_topic": "/netft/netft_data",
        "tf_topic": "/tf_static",
        "base_id": "panda_2_link0",
    },
}


class BagFormatError(ValueError):
    """A bag or its configuration does not match what the reader needs."""


def _rosbags():
    try:
        import rosbags  # noqa: F401
    except ImportError as e:  # pragma: no cover - exercised only without rosbags
        raise ImportError(INSTALL_HINT) from e


def _typestore(ros2: bool = False):
    """A typestore with the standard messages and franka_msgs / tf2_msgs registered."""
    _rosbags()
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    typs: dict[str, Any] = {}
    for name, text in fr.MSG_DEFINITIONS.items():
        if name not in ts.fielddefs:
            typs.update(get_types_from_msg(text, name))
    ts.register(typs)
    return ts


# ---------------------------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------------------------
def load_config(config: Any) -> dict[str, Any]:
    """The authors' scope.yaml (a path) or an already loaded dict, deep-copied."""
    if isinstance(config, (str, Path)):
        p = Path(config)
        if not p.exists():
            raise FileNotFoundError(f"config file not found: {p}")
        import yaml

        cfg = yaml.safe_load(p.read_text())
    elif isinstance(config, dict):
        cfg = copy.deepcopy(config)
    else:
        raise TypeError(f"config must be a path or a dict, got {type(config).__name__}")
    if not isinstance(cfg, dict):
        raise BagFormatError(f"config: expected a mapping at the top level, got {type(cfg)}")
    for key in ARMS:
        if not isinstance(cfg.get(key), dict):
            raise BagFormatError(f"config: missing section {key!r} (arm_1: tool, arm_2: poker)")
        for need in ("arm_id", "state_topic", "tf_topic", "calibration"):
            if need not in cfg[key]:
                raise BagFormatError(f"config: {key}.{need} is missing")
        arm = cfg[key]
        if "gripper_topic" not in arm and "gripper_width" not in arm:
            raise BagFormatError(f"config: {key} needs gripper_topic or a fixed gripper_width")
        if "gripper_topic" not in arm:
            gw = arm["gripper_width"]
            if isinstance(gw, bool) or not isinstance(gw, (int, float)) or not gw >= 0:
                raise BagFormatError(f"config: {key}.gripper_width must be >= 0 (m), got {gw!r}")
        for name in ("F_T_E", "T_ee_sensor"):
            if name in arm:
                _matrix(arm[name], f"{key}.{name}")
        _ee_spec(key, arm)
        if arm.get("netft_sign", 1) not in (1, -1):
            raise BagFormatError(f"config: {key}.netft_sign must be +1 or -1")
    return cfg


def _window(w: Any, what: str) -> tuple[int, int]:
    if not isinstance(w, dict) or "start" not in w or "stop" not in w:
        raise BagFormatError(f"{what} must be a mapping {{start, stop}}, got {w!r}")
    a, b = w["start"], w["stop"]
    if any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) for v in (a, b)):
        raise BagFormatError(f"{what}: start and stop must be integers, got {a!r}, {b!r}")
    if not 0 <= a < b:
        raise BagFormatError(f"{what}: need 0 <= start < stop, got [{a}, {b})")
    return int(a), int(b)


def _windows(cfg: dict, key: str) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """(calibration windows, contact windows) of one arm, one per touch."""
    arm = cfg[key]
    contact = arm.get("contact", cfg.get("contact"))
    if contact is None:
        raise BagFormatError("config: no contact window (top-level 'contact: {start, stop}')")
    contacts = contact if isinstance(contact, list) else [contact]
    if not contacts:
        raise BagFormatError("config: 'contact' is an empty list")
    cons = [_window(c, f"{key} contact window {i}") for i, c in enumerate(contacts)]
    cal = arm["calibration"]
    cals = cal if isinstance(cal, list) else [cal] * len(cons)
    if len(cals) != len(cons):
        raise BagFormatError(
            f"config: {key}.calibration has {len(cals)} windows for {len(cons)} contact windows"
        )
    cals = [_window(c, f"{key} calibration window {i}") for i, c in enumerate(cals)]
    for i, (a, b) in enumerate(cals):
        if b - a < 2:
            raise BagFormatError(f"{key} calibration window {i} [{a}, {b}) needs >= 2 samples")
    return cals, cons


def _matrix(v: Any, what: str) -> np.ndarray:
    """A config's 4x4 rigid transform (row-major nested list), checked."""
    try:
        T = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise BagFormatError(
            f"config: {what} must be a 4x4 matrix of numbers (row-major nested list), got {v!r}"
        ) from None
    if T.shape != (4, 4):
        raise BagFormatError(
            f"config: {what} must be a 4x4 homogeneous matrix (row-major), got shape {T.shape}"
        )
    if not np.isfinite(T).all():
        raise BagFormatError(f"config: {what} has non-finite entries: {T.tolist()}")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > RIGID_TOL:
        raise BagFormatError(f"config: {what}: the bottom row must be [0, 0, 0, 1], got {T[3]}")
    R = T[:3, :3]
    if np.linalg.det(R) < 0:
        raise BagFormatError(
            f"config: {what}: the top-left 3x3 is a reflection (det {np.linalg.det(R):.3g}), "
            "not a rotation"
        )
    if fr.rigid_error(T) > RIGID_TOL:
        raise BagFormatError(
            f"config: {what}: the top-left 3x3 is not a rotation matrix (|R^T R - I| or "
            f"|det R - 1| is {float(fr.rigid_error(T)):.2g} > {RIGID_TOL:g}; write its entries "
            "to 7 decimals or more)"
        )
    return T


def _ee_spec(key: str, arm: dict) -> tuple[str, Any]:
    """Where the config puts E on ``key``'s flange: ``("recorded", None)``, ``("F_z_E", z)`` or
    ``("F_T_E", 4x4)``; the arm's default (``DEFAULT_F_Z_E``) where it says nothing."""
    if "F_T_E" in arm and "F_z_E" in arm:
        raise BagFormatError(
            f"config: {key} has both F_T_E and F_z_E; give one (F_T_E: E in the flange frame; "
            "F_z_E: the recorded F_T_EE with its z translation set to this)"
        )
    if "F_T_E" in arm:
        return "F_T_E", _matrix(arm["F_T_E"], f"{key}.F_T_E")
    z = arm.get("F_z_E", DEFAULT_F_Z_E[key])
    if z is None:
        return "recorded", None
    if isinstance(z, bool) or not isinstance(z, (int, float)) or not math.isfinite(z):
        raise BagFormatError(
            f"config: {key}.F_z_E must be a finite number (m, E's z on the flange) or null (the "
            f"recorded EE), got {z!r}"
        )
    return "F_z_E", float(z)


# ---------------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------------
def _stamp_ns(msg: Any, t_bag: int) -> int:
    st = getattr(getattr(msg, "header", None), "stamp", None)
    if st is None:
        return int(t_bag)
    ns = int(st.sec) * 1_000_000_000 + int(st.nanosec)
    return ns if ns > 0 else int(t_bag)


def _read_topics(
    path: Path, topics: dict[str, str], check: Any = None
) -> dict[str, list[tuple[int, Any]]]:
    """Messages of the named topics (topic -> expected type) as (stamp_ns, msg) lists;
    ``check(counts)`` sees the message count per topic before anything is decoded."""
    _rosbags()
    from rosbags.highlevel import AnyReader, AnyReaderError

    ros2 = path.suffix != ".bag"
    try:
        reader = AnyReader([path], default_typestore=_typestore(ros2))
        reader.open()
    except AnyReaderError as e:
        raise BagFormatError(f"{path}: cannot open the bag: {e}") from e
    try:
        have = {c.topic: c for c in reader.connections}
        missing = [t for t in topics if t not in have]
        if missing:
            raise BagFormatError(
                f"{path}: topic(s) {missing} named in the config are not in the bag; it has "
                f"{sorted(have)}"
            )
        for t, want in topics.items():
            got = have[t].msgtype
            if got != want:
                raise BagFormatError(f"{path}: topic {t!r} has message type {got!r}, need {want!r}")
            if got not in reader.typestore.fielddefs:
                raise BagFormatError(
                    f"{path}: topic {t!r}: unknown message type {got!r} (the bag carries no "
                    "definition of it)"
                )
        if check is not None:
            check({t: sum(c.msgcount for c in reader.connections if c.topic == t) for t in topics})
        out: dict[str, list[tuple[int, Any]]] = {t: [] for t in topics}
        conns = [c for c in reader.connections if c.topic in topics]
        for conn, t_bag, raw in reader.messages(connections=conns):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as e:  # noqa: BLE001 - any decoding failure names the topic
                raise BagFormatError(
                    f"{path}: topic {conn.topic!r}: cannot decode message type "
                    f"{conn.msgtype!r}: {e}"
                ) from e
            out[conn.topic].append((_stamp_ns(msg, t_bag), msg))
        return out
    finally:
        reader.close()


def _sorted(msgs: list[tuple[int, Any]]) -> tuple[np.ndarray, list[Any]]:
    stamps = np.array([s for s, _ in msgs], dtype=np.int64)
    order = np.argsort(stamps, kind="stable")
    return stamps[order], [msgs[i][1] for i in order]


def _nearest(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Index into sorted ``src`` of the stamp nearest each ``dst`` stamp."""
    j = np.clip(np.searchsorted(src, dst), 1, max(len(src) - 1, 1))
    lo = np.maximum(j - 1, 0)
    pick_lo = np.abs(dst - src[lo]) <= np.abs(src[np.minimum(j, len(src) - 1)] - dst)
    return np.where(pick_lo, lo, np.minimum(j, len(src) - 1))


def _tf_chain(msgs: list[tuple[int, Any]], frame: str, topic: str) -> tuple[np.ndarray, str]:
    """``T_root_frame`` from the (static) transforms, composed up the parent chain."""
    parent: dict[str, tuple[str, np.ndarray]] = {}
    for _, m in msgs:
        for tf in m.transforms:
            q = tf.transform.rotation
            t = tf.transform.translation
            x, y, z, w = q.x, q.y, q.z, q.w
            n = math.sqrt(x * x + y * y + z * z + w * w)
            if n == 0:
                raise BagFormatError(f"{topic}: transform to {tf.child_frame_id!r} has a zero quat")
            x, y, z, w = x / n, y / n, z / n, w / n
            T = np.eye(4)
            T[:3, :3] = [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
            T[:3, 3] = [t.x, t.y, t.z]
            parent[tf.child_frame_id.lstrip("/")] = (tf.header.frame_id.lstrip("/"), T)
    if frame not in parent:
        raise BagFormatError(
            f"{topic}: no transform to the arm's base frame {frame!r} (child frames present: "
            f"{sorted(parent)})"
        )
    T = np.eye(4)
    f, seen = frame, set()
    while f in parent and f not in seen:
        seen.add(f)
        p, T_pf = parent[f]
        T = T_pf @ T
        f = p
    return T, f


def _n_eff(x: np.ndarray, n: int) -> np.ndarray:
    """Effective sample count per axis of a mean of ``n`` samples, from the autocorrelation of
    the (bias-free) calibration series ``x (T, D)``: ``n / tau`` with the integrated
    autocorrelation time ``tau = 1 + 2 sum_k rho_k`` summed until rho first drops below 0."""
    T = x.shape[0]
    x = x - x.mean(0)
    f = np.fft.rfft(x, n=2 * T, axis=0)
    ac = np.fft.irfft(f * np.conj(f), axis=0)[:T]
    ac = ac / np.maximum(ac[:1], 1e-300)
    neg = ac < 0
    first = np.where(neg.any(0), neg.argmax(0), T)
    k = np.arange(T)[:, None]
    tau = 1.0 + 2.0 * np.where((k >= 1) & (k < first[None, :]), ac, 0.0).sum(0)
    return n / np.maximum(tau, 1.0)


def _arm_signals(key: str, acfg: dict, data: dict, path: Path, franka_wrench: str) -> dict:
    """Per-sample signals of one arm on its state stamps: T_world_E, wrench in E, width, ..."""
    st_topic = acfg["state_topic"]
    stamps, msgs = _sorted(data[st_topic])
    if not msgs:
        raise BagFormatError(f"{path}: topic {st_topic!r} has no messages")

    def field(name: str) -> np.ndarray:
        try:
            return np.array([np.asarray(getattr(m, name), dtype=np.float64) for m in msgs])
        except AttributeError as e:
            raise BagFormatError(f"{path}: topic {st_topic!r} has no field {name!r}") from e

    O_T_EE = fr.col_major(field("O_T_EE"))
    EE_T_K = fr.col_major(field("EE_T_K"))
    mode, spec = _ee_spec(key, acfg)
    ee: dict[str, Any] = {"E": mode}
    if mode == "recorded":
        O_T_E = O_T_EE
    else:
        if not hasattr(msgs[0], "F_T_EE"):
            raise BagFormatError(
                f"{path}: topic {st_topic!r} has no field 'F_T_EE', so the flange pose that "
                f"{key}'s E needs ({mode}) is unknown; set {key}.F_z_E: null to take the "
                "recorded EE (O_T_EE) as E"
            )
        F_T_EE = fr.col_major(field("F_T_EE"))
        err = fr.rigid_error(F_T_EE)
        if not (err <= RIGID_TOL).all():
            i = int(np.argmax(~(err <= RIGID_TOL)))
            raise BagFormatError(
                f"{path}: topic {st_topic!r}: F_T_EE of state message {i} is not a rigid "
                f"transform (error {float(err[i]):.2g}), so the flange pose O_T_EE @ "
                f"inv(F_T_EE) that {key}'s E needs ({mode}) is unknown; set {key}.F_z_E: null "
                "to take the recorded EE (O_T_EE) as E"
            )
        F_T_E = fr.ee_at_z(F_T_EE, spec) if mode == "F_z_E" else spec
        O_T_E = fr.rebase_ee(O_T_EE, F_T_EE, F_T_E)
        ee.update(
            F_z_E=float(spec) if mode == "F_z_E" else None,
            F_z_EE_recorded=[float(F_T_EE[:, 2, 3].min()), float(F_T_EE[:, 2, 3].max())],
            shift_m=float(np.linalg.norm(O_T_E[:, :3, 3] - O_T_EE[:, :3, 3], axis=-1).max()),
        )
    base = acfg.get("base_id", f"{acfg['arm_id']}_link0")
    T_w_o, root = _tf_chain(data[acfg["tf_topic"]], base, acfg["tf_topic"])
    out: dict[str, Any] = {
        "stamps": stamps,
        "T_world_ee": T_w_o @ O_T_E,
        "q": field("q"),
        "tau": field("tau_ext_hat_filtered"),
        "world_frame": root,
        "ee": ee,
    }
    if "netft_topic" in acfg:
        ft_stamps, ft_msgs = _sorted(data[acfg["netft_topic"]])
        if not ft_msgs:
            raise BagFormatError(f"{path}: topic {acfg['netft_topic']!r} has no messages")
        w_s = np.array(
            [
                [m.wrench.force.x, m.wrench.force.y, m.wrench.force.z]
                + [m.wrench.torque.x, m.wrench.torque.y, m.wrench.torque.z]
                for m in ft_msgs
            ],
            dtype=np.float64,
        )
        idx = _nearest(ft_stamps, stamps)
        sign = float(acfg.get("netft_sign", 1.0))
        T_e_s = np.eye(4)
        if "T_ee_sensor" in acfg:
            T_e_s = _matrix(acfg["T_ee_sensor"], f"{key}.T_ee_sensor")
        out["wrench_sensor"] = sign * w_s[idx]
        out["T_ee_sensor"] = T_e_s
        out["wrench"] = fr.transform_wrench(T_e_s, out["wrench_sensor"])
        out["align_s"] = float(np.abs(ft_stamps[idx] - stamps).max()) * 1e-9
    elif franka_wrench == "K":
        T_e_k = fr.invert(O_T_E) @ O_T_EE @ EE_T_K
        out["wrench"] = fr.franka_wrench_in_ee(field("K_F_ext_hat_K"), T_e_k)
    else:
        out["wrench"] = fr.o_wrench_in_ee(field("O_F_ext_hat_K"), O_T_E, O_T_EE @ EE_T_K)
    if "gripper_topic" in acfg:
        g_stamps, g_msgs = _sorted(data[acfg["gripper_topic"]])
        if not g_msgs:
            raise BagFormatError(f"{path}: topic {acfg['gripper_topic']!r} has no messages")
        pos = [np.abs(np.asarray(m.position, dtype=np.float64)) for m in g_msgs]
        if any(p.shape[0] < 2 for p in pos):
            raise BagFormatError(
                f"{path}: topic {acfg['gripper_topic']!r}: need the two finger joint positions"
            )
        width = np.array([p[0] + p[1] for p in pos])
        out["gripper_width"] = width[_nearest(g_stamps, stamps)]
    else:
        out["gripper_width"] = np.full(len(stamps), 2.0 * float(acfg["gripper_width"]))
    return out


def read_scope_bag(
    path: str | Path,
    config: Any,
    objects: dict[str, Any] | None = None,
    reduce: str = "mean",
    sigma: str = "sample",
    franka_wrench: str = "K",
    floor_var: Any = None,
    min_force: float = 0.1,
    dtype: torch.dtype = torch.float64,
) -> ContactEvent | list[ContactEvent]:
    """Read a dual-arm SCOPE recording (ROS1 ``.bag`` or a ROS2 bag folder) into events.

    Args:
        path: the bag.
        config: the authors' scope.yaml (a path or a dict); layout in the module docstring.
            Each arm's E (``T_world_ee`` and the wrench are in it): ``F_z_E`` / ``F_T_E``,
            by default the authors' (arm_2 at 0.1034 m on the flange, arm_1 as recorded).
        objects: ``{"tool": ..., "poker": ...}`` (also ``arm_1``/``arm_2``): our object names,
            mesh paths or ObjectModels; default: each arm's config ``object.name``/``.mesh``.
        reduce: "mean" (the contact window's mean) or "start" (its first sample, the authors').
        sigma: "sample" (Sigma_m of one sample, the paper) or "mean" (of the window mean).
        franka_wrench: "K" (from ``K_F_ext_hat_K``) or "O" (``O_F_ext_hat_K``, moment about the
            base origin) for arms without a NetFT topic.
        floor_var: ``(6,)`` added to Sigma_m's diagonal (default ``SensorNoise().floor_var``).
        min_force: a contact window whose bias-corrected mean force is below
            ``max(min_force, 5 x its standard error)`` (N) has no contact and is refused.
    Returns:
        A ContactEvent (no truth) for one contact window; a list, one per window, for a list.
    Raises:
        FileNotFoundError: no bag / config. BagFormatError (a ValueError): a topic the config
        names is missing or has another / an undecodable type, a window lies outside the
        recording or has no contact force, the config lacks a key or has a malformed one
        (``F_T_E``, ``T_ee_sensor``: 4x4 rigid; ``F_z_E``: a finite number or null), a recorded
        ``F_T_EE`` needed to move E is not rigid. ImportError: no rosbags.
    """
    from ..calibration import sigma_floor

    if reduce not in ("mean", "start"):
        raise ValueError(f"reduce must be 'mean' or 'start', got {reduce!r}")
    if sigma not in ("sample", "mean"):
        raise ValueError(f"sigma must be 'sample' or 'mean', got {sigma!r}")
    if franka_wrench not in ("K", "O"):
        raise ValueError(f"franka_wrench must be 'K' or 'O', got {franka_wrench!r}")
    if not (isinstance(min_force, (int, float)) and min_force >= 0):
        raise ValueError(f"min_force must be a number >= 0, got {min_force!r}")
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"bag not found: {path}")
    _rosbags()
    cfg = load_config(config)
    floor = (
        sigma_floor().numpy()
        if floor_var is None
        else np.broadcast_to(np.asarray(floor_var, dtype=np.float64), (6,))
    )
    wins = {k: _windows(cfg, k) for k in ARMS}
    objs = _objects(cfg, objects)
    topics: dict[str, str] = {}
    for key in ARMS:
        for tkey, typ in TYPES.items():
            if tkey in cfg[key]:
                topics[cfg[key][tkey]] = typ
    n_touch = len(wins["arm_1"][1])
    if len(wins["arm_2"][1]) != n_touch:
        raise BagFormatError("config: arm_1 and arm_2 have different numbers of contact windows")

    def check(counts: dict[str, int]) -> None:  # every window inside the recording
        for key in ARMS:
            n = counts[cfg[key]["state_topic"]]
            cals, cons = wins[key]
            for kind, ws in (("calibration", cals), ("contact", cons)):
                for i, (a, b) in enumerate(ws):
                    if b > n:
                        raise BagFormatError(
                            f"{key} {kind} window {i} [{a}, {b}) is outside the recording: "
                            f"topic {cfg[key]['state_topic']!r} has {n} samples"
                        )

    data = _read_topics(path, topics, check)
    sig = {k: _arm_signals(k, cfg[k], data, path, franka_wrench) for k in ARMS}
    t0 = min(int(s["stamps"][0]) for s in sig.values())
    events = []
    for i in range(n_touch):
        arms = {}
        stats: dict[str, Any] = {}
        for key, arm in ARMS.items():
            s = sig[key]
            cal, con = wins[key][0][i], wins[key][1][i]
            arms[arm], stats[arm] = _measure(s, key, i, cal, con, reduce, sigma, floor, min_force)
            arms[arm] = ArmMeasurement(object=objs[arm], **arms[arm]).to(dtype)
            stats[arm]["t_contact_s"] = (float(s["stamps"][con[0]]) - t0) * 1e-9
            for name in ("world_frame", "align_s", "ee"):
                if name in s:
                    stats[arm][name] = copy.deepcopy(s[name])
        info = {
            "source": "bag",
            "path": str(path),
            "touch": i,
            "reduce": reduce,
            "sigma": sigma,
            "franka_wrench": franka_wrench,
            "arms": stats,
            "contact_time_offset_s": stats["poker"]["t_contact_s"] - stats["tool"]["t_contact_s"],
        }
        events.append(ContactEvent(arms["poker"], arms["tool"], None, info))
    if isinstance(cfg.get("contact", cfg["arm_1"].get("contact")), list):
        return events
    return events[0]


def _measure(s, key, i, cal, con, reduce, sigma, floor, min_force):
    a, b = cal
    c, d = con
    w = s["wrench"]
    steady = w[a:b]
    bias = steady.mean(0)
    var = steady.var(0, ddof=1)
    n_c = d - c
    n_eff = _n_eff(steady - bias, n_c)
    if reduce == "mean":
        value = (w[c:d] - bias).mean(0)
        k = (c + d - 1) // 2
        tau = (s["tau"][c:d] - s["tau"][a:b].mean(0)).mean(0)
    else:
        value = w[c] - bias
        k = c
        tau = s["tau"][c] - s["tau"][a:b].mean(0)
    cov_diag = var / n_eff if sigma == "mean" else var
    f_norm = float(np.linalg.norm(value[:3]))
    se = math.sqrt(float(var[:3].sum()) / (n_eff[:3].min() if reduce == "mean" else 1.0))
    thresh = max(float(min_force), 5.0 * se)
    if f_norm < thresh:
        raise BagFormatError(
            f"{key} contact window {i} [{c}, {d}): no contact force (|f| = {f_norm:.3g} N after "
            f"the calibration window's bias, below {thresh:.3g} N = max(min_force, 5 standard "
            "errors)); check the window against the recording"
        )
    lo, hi = min(a, c), max(b, d)
    series = {
        "t": torch.as_tensor((s["stamps"][lo:hi] - s["stamps"][lo]) * 1e-9),
        "steady": torch.tensor([a - lo, b - lo]),
        "contact": torch.tensor([c - lo, d - lo]),
        "wrench": torch.as_tensor(w[lo:hi]),
        "bias": torch.as_tensor(bias),
        "tau": torch.as_tensor(s["tau"][lo:hi]),
    }
    if "wrench_sensor" in s:
        series["wrench_sensor"] = torch.as_tensor(s["wrench_sensor"][lo:hi])
        series["T_ee_sensor"] = torch.as_tensor(s["T_ee_sensor"])
    meas = {
        "T_world_ee": torch.as_tensor(s["T_world_ee"][k]),
        "wrench": torch.as_tensor(value),
        "wrench_cov": torch.as_tensor(np.diag(cov_diag + floor)),
        "gripper_width": float(s["gripper_width"][k]),
        "q": torch.as_tensor(s["q"][k]),
        "tau_ext": torch.as_tensor(tau),
        "series": series,
    }
    stats = {"n_eff": [float(v) for v in n_eff], "sample": int(k), "force_n": f_norm}
    return meas, stats


def _objects(cfg: dict, objects: dict[str, Any] | None) -> dict[str, Any]:
    from ..objects import load_object

    objects = dict(objects or {})
    bad = set(objects) - set(ARMS) - set(ARMS.values())
    if bad:
        raise ValueError(f"objects: unknown keys {sorted(bad)} (use 'tool' and 'poker')")
    out = {}
    for key, arm in ARMS.items():
        ref = objects.get(arm, objects.get(key))
        if ref is None:
            o = cfg[key].get("object") or {}
            ref = o.get("name") or o.get("mesh")
        if ref is None:
            raise ValueError(
                f"no object for {arm} ({key}): pass objects={{'{arm}': NAME_OR_MESH}} (the "
                "authors' .pkl SDFs are not readable here) or add {key}.object.name to the config"
            )
        out[arm] = load_object(ref) if isinstance(ref, (str, Path)) else ref
    return out


# ---------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------
def _default(ts: Any, typename: str) -> Any:
    """A message of ``typename`` with every field zero / empty."""
    from rosbags.interfaces import Nodetype

    _, fields = ts.fielddefs[typename]
    np_types = {"float64": np.float64, "float32": np.float32, "uint8": np.uint8}

    def value(desc: Any) -> Any:
        kind, arg = desc
        if kind == Nodetype.BASE:
            t = arg[0]
            return "" if t == "string" else (False if t == "bool" else 0)
        if kind == Nodetype.NAME:
            return _default(ts, arg)
        inner, size = arg
        if kind == Nodetype.ARRAY and inner[0] == Nodetype.BASE and inner[1][0] in np_types:
            return np.zeros(size, dtype=np_types[inner[1][0]])
        if kind == Nodetype.ARRAY:
            return [value(inner) for _ in range(size)]
        if inner[0] == Nodetype.BASE and inner[1][0] in np_types:
            return np.zeros(0, dtype=np_types[inner[1][0]])
        return []

    return ts.types[typename](**{name: value(desc) for name, desc in fields})


def _rig_frames(arm: str) -> tuple[np.ndarray, np.ndarray]:
    """(T_world_base, F_T_EE) of one of our rig's arms."""
    from ..robot import load_rig

    robot, T_wb, q_home = load_rig().arms[arm]
    q = q_home.to(torch.float64)
    poses = robot.link_poses(q)
    T_b_f = poses["panda_link8"].double().numpy() if "panda_link8" in poses else np.eye(4)
    T_b_e = robot.forward_kinematics(q).double().numpy()
    return T_wb.double().numpy(), fr.invert(T_b_f) @ T_b_e


def _quat(R: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return float(x), float(y), float(z), float(w)


def write_scope_bag(
    event_or_sequence: ContactEvent | list[ContactEvent],
    path: str | Path,
    config: Any = None,
    config_out: str | Path | None = None,
) -> dict[str, Any]:
    """Write simulated events (with their raw ``series``) as a bag in the authors' layout.

    One event, or a list of them (several touches, one after the other in time). Per arm the
    state topic carries, at the series' rate, ``O_T_EE`` (column-major) of the event's hand pose
    in the arm's base frame (our rig's bases), ``F_T_EE`` (our flange -> E), ``EE_T_K`` = I,
    ``K_F_ext_hat_K`` = minus the raw wrench in E (libfranka's sign), ``O_F_ext_hat_K`` (base
    axes, moment about the base origin), ``q`` and ``tau_ext_hat_filtered`` (the raw joint
    torques). The poking arm's NetFT topic carries the raw sensor-frame wrench (stamped 0.25 ms
    after the state), the holding arm's gripper topic the finger joints at a tenth of the rate;
    ``/tf_static`` the bases in ``world``. ROS1 for a ``.bag`` path, else a ROS2 bag folder.

    Args:
        config: the topic layout to write (the authors' by default; a path or dict with
            ``arm_1``/``arm_2`` topic keys); windows and objects are filled in.
        config_out: also write the completed config there as YAML.
    Returns:
        The config to read the bag back with (the windows of the events' steady and contact
        series as ``calibration`` and ``contact``; a list of windows for a list of events;
        ``T_ee_sensor`` and ``object.name`` extensions; arm_2's ``F_T_E`` = the ``F_T_EE``
        written, so that E is the event's E and not the reader's default 0.1034 m).
    """
    events = event_or_sequence if isinstance(event_or_sequence, list) else [event_or_sequence]
    if not events:
        raise ValueError("write_scope_bag needs at least one event")
    for j, e in enumerate(events):
        if not isinstance(e, ContactEvent):
            raise TypeError(f"event {j} is a {type(e).__name__}, not a ContactEvent")
        if e.batch_shape:
            raise ValueError(f"event {j} is batched {tuple(e.batch_shape)}; pass a list")
        for arm, need in (("tool", ("wrench",)), ("poker", ("wrench_sensor", "T_ee_sensor"))):
            s = getattr(e, arm).series or {}
            for k in need + ("t", "steady", "contact", "tau"):
                if k not in s:
                    raise ValueError(
                        f"event {j}: {arm}.series has no {k!r}; write_scope_bag needs the raw "
                        "signals of simulated events (st.sim.sample_dual_arm_event)"
                    )
            if getattr(e, arm).q is None:
                raise ValueError(f"event {j}: {arm}.q is missing")
    _rosbags()
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path} exists; write_scope_bag does not overwrite")
    layout = copy.deepcopy(DEFAULT_LAYOUT) if config is None else load_layout(config)
    ros2 = path.suffix != ".bag"
    ts = _typestore(ros2)
    frames = {k: _rig_frames(arm) for k, arm in ARMS.items()}
    cfg = copy.deepcopy(layout)
    cals: dict[str, list] = {k: [] for k in ARMS}
    cons: list[dict] = []
    msgs: list[tuple[str, int, Any]] = []
    t_start = 1_600_000_000 * 10**9
    offset = 0  # samples written so far
    t_off = t_start
    for e in events:
        tool, poker = e.tool.series, e.poker.series
        n = int(tool["wrench"].shape[0])
        if int(poker["wrench_sensor"].shape[0]) != n:
            raise ValueError("the two arms' series have different lengths")
        t = np.asarray(tool["t"], dtype=np.float64)
        stamps = t_off + np.round((t - t[0]) * 1e9).astype(np.int64)
        dt = int(np.round(np.median(np.diff(t)) * 1e9)) if n > 1 else 1_000_000
        co = np.asarray(tool["contact"])
        cons.append({"start": int(co[0]) + offset, "stop": int(co[1]) + offset})
        for key, arm in ARMS.items():
            m = getattr(e, arm)
            s = m.series
            acfg = layout[key]
            T_wb, F_T_EE = frames[key]
            O_T_EE = fr.invert(T_wb) @ m.T_world_ee.double().numpy()
            if arm == "tool":
                w_e = np.asarray(s["wrench"], dtype=np.float64)
            else:
                T_e_s = np.asarray(s["T_ee_sensor"], dtype=np.float64)
                w_s = np.asarray(s["wrench_sensor"], dtype=np.float64)
                w_e = fr.transform_wrench(T_e_s, w_s)
            R, p = O_T_EE[:3, :3], O_T_EE[:3, 3]
            f_o = w_e[:, :3] @ R.T
            m_o = w_e[:, 3:] @ R.T + np.cross(p, f_o)
            tau = np.asarray(s["tau"], dtype=np.float64)
            q = m.q.double().numpy()
            sa, sb = np.asarray(s["steady"])
            cals[key].append({"start": int(sa) + offset, "stop": int(sb) + offset})
            for k in range(n):
                msg = _default(ts, STATE_TYPE)
                _stamp(msg.header, int(stamps[k]), k + offset + 1)
                msg.O_T_EE[:] = fr.to_col_major(O_T_EE)
                msg.F_T_EE[:] = fr.to_col_major(F_T_EE)
                msg.EE_T_K[:] = fr.to_col_major(np.eye(4))
                msg.K_F_ext_hat_K[:] = -w_e[k]
                msg.O_F_ext_hat_K[:] = -np.concatenate([f_o[k], m_o[k]])
                msg.q[:] = q
                msg.tau_ext_hat_filtered[:] = tau[k]
                msg.time = (stamps[k] - t_start) * 1e-9
                msgs.append((acfg["state_topic"], int(stamps[k]), msg))
            if "netft_topic" in acfg:
                w_ft = np.asarray(s["wrench_sensor"] if arm == "poker" else s["wrench"])
                for k in range(n):
                    msg = _default(ts, TYPES["netft_topic"])
                    stamp = int(stamps[k]) + dt // 4
                    _stamp(msg.header, stamp, k + offset + 1)
                    msg.header.frame_id = "ft_sensor"
                    f, tq = msg.wrench.force, msg.wrench.torque
                    f.x, f.y, f.z, tq.x, tq.y, tq.z = (float(v) for v in w_ft[k])
                    msgs.append((acfg["netft_topic"], stamp, msg))
                if arm == "poker":
                    acfg_out = cfg[key]
                    acfg_out["T_ee_sensor"] = np.asarray(s["T_ee_sensor"]).tolist()
            if "gripper_topic" in acfg:
                half = float(m.gripper_width) / 2
                for k in range(0, n, 10):
                    msg = _default(ts, TYPES["gripper_topic"])
                    _stamp(msg.header, int(stamps[k]), k // 10 + 1)
                    msg.name = ["panda_finger_joint1", "panda_finger_joint2"]
                    msg.position = np.array([half, half])
                    msg.velocity = np.zeros(2)
                    msg.effort = np.zeros(2)
                    msgs.append((acfg["gripper_topic"], int(stamps[k]), msg))
            else:
                cfg[key]["gripper_width"] = float(m.gripper_width) / 2
        offset += n
        t_off = int(stamps[-1]) + dt
    for key, arm in ARMS.items():
        # the bag's F_T_EE is our rig's flange -> E, so E is the recorded EE on both arms; say
        # so where the reader's default would move it (arm_2: the authors' 0.1034 m, our poker's
        # E is the centre of its mounting disk)
        cfg[key].pop("F_z_E", None)
        cfg[key].pop("F_T_E", None)
        if DEFAULT_F_Z_E[key] is not None:
            cfg[key]["F_T_E"] = frames[key][1].tolist()
        cfg[key]["calibration"] = cals[key] if len(events) > 1 else cals[key][0]
        name = getattr(getattr(events[0], arm).object, "name", None)
        if name:
            from .npz import object_ref

            cfg[key]["object"] = {"name": object_ref(getattr(events[0], arm).object)}
        cfg[key].pop("contact", None)
    cfg["contact"] = cons if len(events) > 1 else cons[0]
    _write(path, ts, ros2, msgs, layout, frames, t_start)
    if config_out is not None:
        import yaml

        Path(config_out).write_text(yaml.safe_dump(cfg, sort_keys=False))
    return cfg


def load_layout(config: Any) -> dict[str, Any]:
    """The topic part of a config (windows not needed), with the authors' defaults filled."""
    if isinstance(config, (str, Path)):
        import yaml

        config = yaml.safe_load(Path(config).read_text())
    if not isinstance(config, dict):
        raise TypeError(f"config must be a path or a dict, got {type(config).__name__}")
    out = copy.deepcopy(DEFAULT_LAYOUT)
    for key in ARMS:
        out[key].update(copy.deepcopy(config.get(key, {})))
    for k, v in config.items():
        if k not in ARMS:
            out[k] = copy.deepcopy(v)
    return out


def _stamp(header: Any, ns: int, seq: int) -> None:
    header.stamp.sec = int(ns // 1_000_000_000)
    header.stamp.nanosec = int(ns % 1_000_000_000)
    if hasattr(header, "seq"):
        header.seq = seq


def _write(path, ts, ros2, msgs, layout, frames, t_start) -> None:
    tf = _default(ts, TYPES["tf_topic"])
    tfs = []
    for key in ARMS:
        T_wb = frames[key][0]
        x = _default(ts, "geometry_msgs/msg/TransformStamped")
        _stamp(x.header, t_start, 0)
        x.header.frame_id = "world"
        x.child_frame_id = layout[key].get("base_id", f"{layout[key]['arm_id']}_link0")
        tr, rot = x.transform.translation, x.transform.rotation
        tr.x, tr.y, tr.z = (float(v) for v in T_wb[:3, 3])
        rot.x, rot.y, rot.z, rot.w = _quat(T_wb[:3, :3])
        tfs.append(x)
    tf.transforms = tfs
    tf_topics = sorted({layout[k]["tf_topic"] for k in ARMS})
    msgs = [(t, t_start, tf) for t in tf_topics] + msgs
    msgs.sort(key=lambda m: m[1])
    if ros2:
        from rosbags.rosbag2 import Writer

        writer = Writer(path, version=8)
        ser = ts.serialize_cdr
    else:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
        ser = ts.serialize_ros1
    with writer:
        conns = {}
        for topic, _, msg in msgs:
            if topic not in conns:
                typ = type(msg).__msgtype__
                conns[topic] = writer.add_connection(topic, typ, typestore=ts)
        for topic, stamp, msg in msgs:
            typ = type(msg).__msgtype__
            writer.write(conns[topic], stamp, ser(msg, typ))
