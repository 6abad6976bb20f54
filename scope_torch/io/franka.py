"""libfranka's frames and signs, and the message definitions a Franka bag carries.

Everything here is numpy, float64, batched over leading dimensions. Sources (read, not copied):
libfranka ``include/franka/robot_state.h`` and ``robot.h`` (0.15.0), franka_ros
``franka_msgs/msg/FrankaState.msg``, libfranka issues #26 and #112, and the SCOPE authors'
``scripts/franka_arm.py`` (github MMintLab/scope).

Frames (libfranka's names):

* ``O``: the arm's base frame (``<arm_id>_link0``; ``/tf_static`` gives it in the world).
* ``F``: the flange (``panda_link8``). ``NE``: the nominal end effector set in Desk;
  ``EE``: the end effector (``F_T_EE = F_T_NE @ NE_T_EE``; with the Franka Hand and no
  ``setEE``: 0.1034 m along the flange's z, rotated -45 deg about z, fingers closing along y).
  ``O_T_EE`` is the pose of *that* EE: an EE moved in Desk (a tool tip) moves ``O_T_EE`` with
  it. Another frame E on the flange is at ``O_T_EE @ inv(F_T_EE) @ F_T_E`` (:func:`rebase_ee`);
  the SCOPE authors' ``correct_O_T_EE`` does this on the poking arm with ``F_T_E`` = ``F_T_EE``
  with its z set to 0.1034 m (:func:`ee_at_z`, :data:`HAND_EE_Z`).
* ``K``: the stiffness frame, ``EE_T_K`` (identity unless ``setK`` was called).
* Every pose in ``FrankaState`` (``O_T_EE``, ``F_T_EE``, ``EE_T_K``, ...) is a 4x4 matrix stored
  **column-major** in 16 doubles: ``T = np.reshape(a, (4, 4)).T`` (:func:`col_major`).

Signs: ``K_F_ext_hat_K`` and ``O_F_ext_hat_K`` are the estimated external wrench "acting on the
stiffness frame"; robot_state.h: "Forces applied by the robot to the environment are positive,
while forces applied by the environment on the robot are negative" (the behaviour reported in
libfranka issue #26: pulling the hand down along K's z gives a negative z). The load the
environment applies to the hand (and to an object held rigidly in it) is therefore
``-K_F_ext_hat_K``; the SCOPE authors negate both signals too.

Reference point: ``K_F_ext_hat_K`` is expressed in K and taken about K's origin (it is the
wrench at the stiffness frame, in that frame). ``O_F_ext_hat_K`` is the same wrench with axes of
the base frame; robot_state.h does not say about which point its moment is taken. Its reading
matters: if the moment is about the base origin (what the authors' code assumes: it carries
``O_F_ext_hat_K`` to the world with the full adjoint, p x f included; and the relation between
the two signals that a Franka engineer posted in libfranka issue #112 uses a skew matrix, which
a pure rotation would not need), rotating it into E without the ``- p x f`` shift leaves moment
errors of |p| |f|, the arm's reach (~0.5 m) times the contact force. This module therefore
reads the wrench from ``K_F_ext_hat_K`` and ``EE_T_K`` (no ambiguity), and
:func:`moment_reference_check` tells, on any recording that has both signals, which reading of
``O_F_ext_hat_K`` is the right one.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "FRANKA_STATE_MSG",
    "FRANKA_ERRORS_MSG",
    "TF_MESSAGE_MSG",
    "MSG_DEFINITIONS",
    "HAND_EE_Z",
    "col_major",
    "to_col_major",
    "invert",
    "rigid_error",
    "ee_at_z",
    "rebase_ee",
    "transform_wrench",
    "franka_wrench_in_ee",
    "o_wrench_in_ee",
    "moment_reference_check",
]

#: The Franka Hand's default end effector: 0.1034 m along the flange's z (what Desk sets for the
#: hand; franka_description's ``panda_hand_tcp``). The SCOPE authors' ``correct_O_T_EE`` puts the
#: poking arm's E there whatever EE Desk had (their Desk EE was at a tool tip, 0.1557244 m).
HAND_EE_Z = 0.1034

# franka_msgs/FrankaState as franka_ros defines it (an interface specification; a bag written
# by ROS carries its own copy, which the reader uses).
FRANKA_STATE_MSG = """\
std_msgs/Header header
float64[6] cartesian_collision
float64[6] cartesian_contact
float64[7] q
float64[7] q_d
float64[7] dq
float64[7] dq_d
float64[7] ddq_d
float64[7] theta
float64[7] dtheta
float64[7] tau_J
float64[7] dtau_J
float64[7] tau_J_d
float64[6] K_F_ext_hat_K
float64[2] elbow
float64[2] elbow_d
float64[2] elbow_c
float64[2] delbow_c
float64[2] ddelbow_c
float64[7] joint_collision
float64[7] joint_contact
float64[6] O_F_ext_hat_K
float64[6] O_dP_EE_d
float64[3] O_ddP_O
float64[6] O_dP_EE_c
float64[6] O_ddP_EE_c
float64[7] tau_ext_hat_filtered
float64 m_ee
float64[3] F_x_Cee
float64[9] I_ee
float64 m_load
float64[3] F_x_Cload
float64[9] I_load
float64 m_total
float64[3] F_x_Ctotal
float64[9] I_total
float64[16] O_T_EE
float64[16] O_T_EE_d
float64[16] O_T_EE_c
float64[16] F_T_EE
float64[16] F_T_NE
float64[16] NE_T_EE
float64[16] EE_T_K
float64 time
float64 control_command_success_rate
uint8 ROBOT_MODE_OTHER=0
uint8 ROBOT_MODE_IDLE=1
uint8 ROBOT_MODE_MOVE=2
uint8 ROBOT_MODE_GUIDING=3
uint8 ROBOT_MODE_REFLEX=4
uint8 ROBOT_MODE_USER_STOPPED=5
uint8 ROBOT_MODE_AUTOMATIC_ERROR_RECOVERY=6
uint8 robot_mode
franka_msgs/Errors current_errors
franka_msgs/Errors last_motion_errors
"""

_ERRORS = (
    "joint_position_limits_violation cartesian_position_limits_violation "
    "self_collision_avoidance_violation joint_velocity_violation cartesian_velocity_violation "
    "force_control_safety_violation joint_reflex cartesian_reflex "
    "max_goal_pose_deviation_violation max_path_pose_deviation_violation "
    "cartesian_velocity_profile_safety_violation "
    "joint_position_motion_generator_start_pose_invalid "
    "joint_motion_generator_position_limits_violation "
    "joint_motion_generator_velocity_limits_violation "
    "joint_motion_generator_velocity_discontinuity "
    "joint_motion_generator_acceleration_discontinuity "
    "cartesian_position_motion_generator_start_pose_invalid "
    "cartesian_motion_generator_elbow_limit_violation "
    "cartesian_motion_generator_velocity_limits_violation "
    "cartesian_motion_generator_velocity_discontinuity "
    "cartesian_motion_generator_acceleration_discontinuity "
    "cartesian_motion_generator_elbow_sign_inconsistent "
    "cartesian_motion_generator_start_elbow_invalid "
    "cartesian_motion_generator_joint_position_limits_violation "
    "cartesian_motion_generator_joint_velocity_limits_violation "
    "cartesian_motion_generator_joint_velocity_discontinuity "
    "cartesian_motion_generator_joint_acceleration_discontinuity "
    "cartesian_position_motion_generator_invalid_frame "
    "force_controller_desired_force_tolerance_violation controller_torque_discontinuity "
    "start_elbow_sign_inconsistent communication_constraints_violation power_limit_violation "
    "joint_p2p_insufficient_torque_for_planning tau_j_range_violation instability_detected "
    "joint_move_in_wrong_direction cartesian_spline_motion_generator_violation "
    "joint_via_motion_generator_planning_joint_limit_violation "
    "base_acceleration_initialization_timeout base_acceleration_invalid_reading"
).split()
FRANKA_ERRORS_MSG = "".join(f"bool {e}\n" for e in _ERRORS)

TF_MESSAGE_MSG = "geometry_msgs/TransformStamped[] transforms\n"

MSG_DEFINITIONS = {
    "franka_msgs/msg/FrankaState": FRANKA_STATE_MSG,
    "franka_msgs/msg/Errors": FRANKA_ERRORS_MSG,
    "tf2_msgs/msg/TFMessage": TF_MESSAGE_MSG,
}


def col_major(a) -> np.ndarray:
    """``(..., 16)`` libfranka column-major poses -> ``(..., 4, 4)`` matrices."""
    a = np.asarray(a, dtype=np.float64)
    return a.reshape(a.shape[:-1] + (4, 4)).swapaxes(-1, -2)


def to_col_major(T) -> np.ndarray:
    """``(..., 4, 4)`` -> ``(..., 16)`` in libfranka's column-major order."""
    T = np.asarray(T, dtype=np.float64)
    return T.swapaxes(-1, -2).reshape(T.shape[:-2] + (16,))


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``(..., 4, 4)``."""
    R, p = T[..., :3, :3], T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = R.swapaxes(-1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ p[..., None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def rigid_error(T: np.ndarray) -> np.ndarray:
    """How far ``(..., 4, 4)`` is from a proper rigid transform: the largest of
    ``|R^T R - I|``, ``|det R - 1|`` and the bottom row's distance from ``[0, 0, 0, 1]``, per
    matrix (``inf`` where an entry is not finite)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    eye = np.eye(3)
    err = np.maximum(
        np.abs(R.swapaxes(-1, -2) @ R - eye).max((-1, -2)),
        np.abs(np.linalg.det(R) - 1.0),
    )
    err = np.maximum(err, np.abs(T[..., 3, :] - [0.0, 0.0, 0.0, 1.0]).max(-1))
    return np.where(np.isfinite(T).all((-1, -2)), err, np.inf)


def ee_at_z(F_T_EE: np.ndarray, z: float) -> np.ndarray:
    """``F_T_EE`` with its z translation replaced by ``z`` (rotation, x, y kept): the E of the
    SCOPE authors' ``correct_O_T_EE`` for ``z = HAND_EE_Z``."""
    out = np.array(F_T_EE, dtype=np.float64, copy=True)
    out[..., 2, 3] = z
    return out


def rebase_ee(O_T_EE: np.ndarray, F_T_EE: np.ndarray, F_T_E: np.ndarray) -> np.ndarray:
    """The pose in O of another frame E on the flange: ``O_T_F @ F_T_E`` with the flange pose
    ``O_T_F = O_T_EE @ inv(F_T_EE)`` (all ``(..., 4, 4)``, broadcast)."""
    return np.asarray(O_T_EE, dtype=np.float64) @ invert(np.asarray(F_T_EE, np.float64)) @ F_T_E


def transform_wrench(T_a_b: np.ndarray, w_b: np.ndarray) -> np.ndarray:
    """A wrench ``[f; m]`` in frame b about b's origin -> in frame a about a's origin.

    ``f_a = R f_b``, ``m_a = R m_b + p x f_a`` with ``(R, p)`` the pose of b in a.
    """
    R, p = T_a_b[..., :3, :3], T_a_b[..., :3, 3]
    f = (R @ w_b[..., :3, None])[..., 0]
    m = (R @ w_b[..., 3:, None])[..., 0] + np.cross(p, f)
    return np.concatenate([f, m], -1)


def franka_wrench_in_ee(K_F_ext_hat_K: np.ndarray, T_e_k: np.ndarray) -> np.ndarray:
    """The load the environment applies to the hand, in E about E's origin, from libfranka's
    ``K_F_ext_hat_K`` (in K, about K's origin, robot-on-environment sign) and the stiffness
    frame's pose ``T_e_k`` in E: ``-transform_wrench(T_e_k, K_F)``."""
    return -transform_wrench(T_e_k, np.asarray(K_F_ext_hat_K, dtype=np.float64))


def o_wrench_in_ee(
    O_F_ext_hat_K: np.ndarray, O_T_E: np.ndarray, O_T_K: np.ndarray, about: str = "base_origin"
) -> np.ndarray:
    """The same load from ``O_F_ext_hat_K`` (base-frame axes), under one reading of its moment:
    ``about="base_origin"`` (moment about O's origin; shifted to E by ``- p_E x f``) or
    ``about="K"`` (moment about K's origin, only rotated; shifted from K to E)."""
    w = -np.asarray(O_F_ext_hat_K, dtype=np.float64)
    R = O_T_E[..., :3, :3]
    Rt = R.swapaxes(-1, -2)
    f_o, m_o = w[..., :3], w[..., 3:]
    if about == "base_origin":
        m_at_e = m_o - np.cross(O_T_E[..., :3, 3], f_o)
    elif about == "K":
        m_at_e = m_o + np.cross(O_T_K[..., :3, 3] - O_T_E[..., :3, 3], f_o)
    else:
        raise ValueError(f"about must be 'base_origin' or 'K', got {about!r}")
    f = (Rt @ f_o[..., None])[..., 0]
    m = (Rt @ m_at_e[..., None])[..., 0]
    return np.concatenate([f, m], -1)


def moment_reference_check(
    O_F_ext_hat_K: np.ndarray, K_F_ext_hat_K: np.ndarray, O_T_K: np.ndarray
) -> dict[str, float]:
    """Which point is ``O_F_ext_hat_K``'s moment taken about? Residuals (N m, RMS over samples)
    of ``m_O`` against the rotated ``K_F_ext_hat_K`` moment (``"K"``) and against it plus the
    base-origin lever arm ``p_K x f_O`` (``"base_origin"``); the smaller one is the reading
    of your robot's firmware. ``"force"`` (N) checks that the forces agree at all. Inputs
    ``(N, 6)``, ``(N, 6)``, ``(N, 4, 4)`` (``O_T_K = O_T_EE @ EE_T_K``)."""
    O_F = np.asarray(O_F_ext_hat_K, dtype=np.float64)
    K_F = np.asarray(K_F_ext_hat_K, dtype=np.float64)
    R, p = O_T_K[..., :3, :3], O_T_K[..., :3, 3]
    f_rot = (R @ K_F[..., :3, None])[..., 0]
    m_rot = (R @ K_F[..., 3:, None])[..., 0]

    def rms(x: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.sum(x**2, -1))))

    return {
        "force": rms(O_F[..., :3] - f_rot),
        "K": rms(O_F[..., 3:] - m_rot),
        "base_origin": rms(O_F[..., 3:] - (m_rot + np.cross(p, f_rot))),
    }
