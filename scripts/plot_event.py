#!/usr/bin/env python
"""Picture of one simulated SCOPE contact event: docs/event.png by default.

Left: both objects (shaded meshes) at their true world poses, the finger pads of the holding
hand and the poker's sensor mount, both hand frames E (x red, y green, z blue), the contact
point and the force on the tool (the arrow ends at the contact), and a close-up of the
contact. Right: the raw force signals of both arms with the steady (Sigma_m calibration) and
contact windows.

    python scripts/plot_event.py [--seed 0] [--tool wrench] [--poker poker] [--out docs/event.png]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from scope_torch import geometry as geo  # noqa: E402
from scope_torch import sim  # noqa: E402
from scope_torch.sim._common import load_rig_cached, rig_arms  # noqa: E402
from scope_torch.sim.gripper import keepout_from_robot  # noqa: E402

REPO = Path(__file__).resolve().parent.parent


def _mesh(ax, obj, T_world_obj, color, alpha=0.35):
    """The object's mesh as shaded faces (Poly3DCollection) plus its sharp edges."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    mesh = obj.mesh
    v = geo.transform_points(T_world_obj, torch.as_tensor(mesh.vertices, dtype=torch.float64))
    v = v.numpy()
    tris = v[np.asarray(mesh.faces)]
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    shade = 0.55 + 0.45 * np.abs(n @ light)
    rgb = np.array(matplotlib.colors.to_rgb(color))
    fc = np.clip(rgb[None] * shade[:, None], 0, 1)
    ax.add_collection3d(
        Poly3DCollection(tris, facecolors=np.c_[fc, np.full(len(fc), alpha)], edgecolors="none")
    )
    if len(mesh.face_adjacency):
        edges = mesh.face_adjacency_edges[mesh.face_adjacency_angles > np.radians(30)]
        for e in v[edges]:
            ax.plot(e[:, 0], e[:, 1], e[:, 2], color=color, lw=0.6, alpha=0.9)


def _box_edges(ax, T_world_ee, keepout, color, alpha=0.5):
    T_ee_prim = geo.invert(keepout.T_prim_ee)
    corners = torch.tensor(
        [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=torch.float64
    )
    pairs = [
        (i, j)
        for i in range(8)
        for j in range(i + 1, 8)
        if int((corners[i] != corners[j]).sum()) == 1
    ]
    for k in range(len(keepout)):
        if int(keepout.kind[k]) != 0 or "finger" not in keepout.links[k]:
            continue
        p = geo.transform_points(T_world_ee @ T_ee_prim[k], corners * keepout.size[k]).numpy()
        for i, j in pairs:
            ax.plot(*zip(p[i], p[j], strict=True), color=color, lw=0.7, alpha=alpha)


def _cylinders(ax, T_world_ee, keepout, color, alpha=0.5):
    T_ee_prim = geo.invert(keepout.T_prim_ee)
    th = torch.linspace(0, 2 * np.pi, 25, dtype=torch.float64)
    for k in range(len(keepout)):
        if int(keepout.kind[k]) != 1:
            continue
        r, h = float(keepout.size[k, 0]), float(keepout.size[k, 1])
        for z in (-h, h):
            ring = torch.stack((r * th.cos(), r * th.sin(), torch.full_like(th, z)), -1)
            p = geo.transform_points(T_world_ee @ T_ee_prim[k], ring).numpy()
            ax.plot(p[:, 0], p[:, 1], p[:, 2], color=color, lw=0.7, alpha=alpha)


def _frame(ax, T, length, label):
    o = T[:3, 3].numpy()
    for i, c in enumerate(("tab:red", "tab:green", "tab:blue")):
        d = T[:3, i].numpy() * length
        ax.quiver(*o, *d, color=c, lw=1.5, arrow_length_ratio=0.15)
    ax.text(*(o - 0.012 * T[:3, 2].numpy()), label, fontsize=8)


def _scene(ax, event, arms, zoom=None):
    T_wt_e, T_wp_e = event.tool.T_world_ee, event.poker.T_world_ee
    T_wt = T_wt_e @ event.truth.T_ee_obj["tool"]
    T_wp = T_wp_e @ event.truth.T_ee_obj["poker"]
    _mesh(ax, event.tool.object, T_wt, "tab:orange")
    _mesh(ax, event.poker.object, T_wp, "tab:blue")
    ko_t = keepout_from_robot(arms["tool"].robot, event.tool.object.grasp_width)
    ko_p = keepout_from_robot(arms["poker"].robot, event.poker.object.grasp_width)
    _box_edges(ax, T_wt_e, ko_t, "0.35")
    _cylinders(ax, T_wp_e, ko_p, "0.35")
    L = 0.03 if zoom is None else 0.01
    if zoom is None:
        _frame(ax, T_wt_e, L, "E tool")
        _frame(ax, T_wp_e, L, "E poker")
    c = event.truth.contact_point.numpy()
    f = event.truth.contact_force.numpy()
    ax.scatter(*c, color="k", s=30, depthshade=False, label="contact")
    scale = (0.06 if zoom is None else 0.015) / max(np.linalg.norm(f), 1e-9)
    ax.quiver(
        *(c - f * scale),
        *(f * scale),
        color="crimson",
        lw=2.5,
        arrow_length_ratio=0.2,
        label=f"force on tool ({np.linalg.norm(f):.1f} N)",
    )
    if zoom is None:
        pts = np.concatenate(
            [
                geo.transform_points(T_wt, event.tool.object.surface_points).numpy(),
                geo.transform_points(T_wp, event.poker.object.surface_points).numpy(),
                T_wt_e[None, :3, 3].numpy(),
                T_wp_e[None, :3, 3].numpy(),
            ]
        )
        mid = 0.5 * (pts.max(0) + pts.min(0))
        half = 0.5 * float((pts.max(0) - pts.min(0)).max()) + 0.01
    else:
        mid, half = c, zoom
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))
    for lab, setter in (("x", ax.set_xlabel), ("y", ax.set_ylabel), ("z", ax.set_zlabel)):
        setter(f"world {lab} (m)", fontsize=8)
    ax.tick_params(labelsize=6)
    ax.view_init(elev=18, azim=-70)


def plot_event(event, out: Path) -> Path:
    arms = rig_arms(load_rig_cached())
    fig = plt.figure(figsize=(13, 9))
    gs = fig.add_gridspec(2, 2, width_ratios=(1.0, 1.15))
    ax = fig.add_subplot(gs[0, 0], projection="3d")
    _scene(ax, event, arms)
    info = event.info
    tx, tz, tt = info["tool_xzt"]
    px, pz, pt = info["poker_xzt"]
    ax.set_title(
        f"{event.tool.object.name} (orange) poked by {event.poker.object.name} (blue), "
        f"seed {info.get('seed')}\ngrey: finger boxes, sensor and mount; E frames x/y/z = "
        f"red/green/blue\ntrue in-hand poses: tool x {tx * 100:+.1f} cm z {tz * 100:+.1f} cm "
        f"th {np.degrees(tt):+.0f} deg;\npoker x {px * 100:+.1f} cm z {pz * 100:+.1f} cm "
        f"th {np.degrees(pt):+.1f} deg",
        fontsize=9,
    )
    ax.legend(loc="upper left", fontsize=8)
    az = fig.add_subplot(gs[1, 0], projection="3d")
    _scene(az, event, arms, zoom=0.02)
    az.set_title(
        f"at the contact (+-2 cm): poker axis {info['poker_tilt_deg']:.0f} deg from the "
        f"normal,\nforce {info['cone_angle_deg']:.0f} deg off the normal (friction cone "
        f"{np.degrees(np.arctan(info['config']['mu'])):.0f} deg)",
        fontsize=9,
    )

    # signals
    for row, (arm, name) in enumerate(
        (
            ("tool", "holding arm: Franka estimate from joint torques"),
            ("poker", "poking arm: ATI Gamma"),
        )
    ):
        a2 = fig.add_subplot(gs[row, 1])
        m = getattr(event, arm)
        s = m.series
        t = s["t"].numpy()
        w = (s["wrench"] - s["bias"]).numpy()
        for i, (lab, col) in enumerate(
            zip(("fx", "fy", "fz"), ("tab:red", "tab:green", "tab:blue"), strict=True)
        ):
            a2.plot(t, w[:, i], color=col, lw=0.6, label=lab)
            a2.axhline(float(m.wrench[i]), color=col, lw=1.2, ls="--")
        st, ct = s["steady"].tolist(), s["contact"].tolist()
        a2.axvspan(t[st[0]], t[st[1] - 1], color="0.85", label="steady (Sigma_m)")
        a2.axvspan(t[ct[0]], t[ct[1] - 1], color="tab:olive", alpha=0.2, label="contact window")
        sd = m.wrench_cov.diagonal()[:3].sqrt().tolist()
        a2.set_title(f"{name}; sigma_f = {sd[0]:.2f}, {sd[1]:.2f}, {sd[2]:.2f} N", fontsize=9)
        a2.set_ylabel("force in E, bias removed (N)")
        a2.grid(alpha=0.3)
        if row == 1:
            a2.set_xlabel("time (s); dashed: the event's wrench (contact-window mean)")
        a2.legend(fontsize=7, ncol=5, loc="lower left")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tool", default="wrench")
    p.add_argument("--poker", default="poker")
    p.add_argument("--out", default=str(REPO / "docs" / "event.png"))
    a = p.parse_args(argv)
    event = sim.sample_dual_arm_event(tool=a.tool, poker=a.poker, seed=a.seed)
    out = plot_event(event, Path(a.out))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
