"""Figures (matplotlib, headless): SCOPE convergence and the posterior in 3D."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from . import geometry as geo

__all__ = ["particle_errors", "plot_convergence", "plot_posterior"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def particle_errors(
    xzt: torch.Tensor, nominal: torch.Tensor, T_true: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Translation (cm) and rotation (deg) error of each pose particle ``(..., N, 3)``."""
    T = geo.se2_to_matrix(xzt) @ nominal.to(xzt)
    Tt = T_true.to(xzt)[..., None, :, :]
    dp = T[..., :3, 3] - Tt[..., :3, 3]
    trans = 100 * dp[..., [0, 2]].norm(dim=-1)
    from .metrics import rotation_angle

    rot = torch.rad2deg(rotation_angle(T[..., :3, :3], Tt[..., :3, :3].expand_as(T[..., :3, :3])))
    return trans, rot


def plot_convergence(result: Any, truth: Any, path: str | Path) -> Path:
    """The paper's convergence plot: weighted mean error per iteration with +-2 sigma bands."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    its = range(1, len(result.history) + 1)
    for ax, unit in zip(axes, ("trans", "rot"), strict=True):
        for k, color in (("poker", "tab:blue"), ("tool", "tab:orange")):
            means, stds = [], []
            for h in result.history:
                tr, rt = particle_errors(h[f"xzt_{k}"], result.nominal[k], truth.T_ee_obj[k])
                e = tr if unit == "trans" else rt
                w = h["weights"]
                m = (w * e).sum(-1)
                s = ((w * (e - m[..., None]) ** 2).sum(-1)).sqrt()
                means.append(float(m))
                stds.append(float(s))
            mt, st = torch.tensor(means), torch.tensor(stds)
            label = k if k == "poker" else "tool"
            ax.plot(list(its), means, color=color, label=label)
            ax.fill_between(
                list(its), (mt - 2 * st).tolist(), (mt + 2 * st).tolist(), color=color, alpha=0.2
            )
        ax.set_xlabel("SCOPE iteration")
        ax.set_ylabel("translation error (cm)" if unit == "trans" else "rotation error (deg)")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle("SCOPE convergence: weighted mean error, +-2 sigma shaded")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_posterior(result: Any, event: Any, path: str | Path, n_mesh_points: int = 1500) -> Path:
    """3D view: both objects at the estimated (solid) and true (faint) poses, contact particles
    of the kept pairs, and the true contact point."""
    plt = _plt()
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(111, projection="3d")
    est = result.estimate()
    for k, color in (("poker", "tab:blue"), ("tool", "tab:orange")):
        m = getattr(event, k)
        pts = m.object.surface_points.to(torch.float64)
        step = max(1, pts.shape[0] // n_mesh_points)
        pts = pts[::step]
        Tw = m.T_world_ee.to(torch.float64)
        pe = geo.transform_points(Tw @ est[k].to(torch.float64), pts)
        ax.scatter(*pe.T.tolist(), s=1, color=color, alpha=0.5, label=f"{k} (estimate)")
        if event.truth is not None:
            pt = geo.transform_points(Tw @ event.truth.T_ee_obj[k].to(torch.float64), pts)
            ax.scatter(*pt.T.tolist(), s=1, color="gray", alpha=0.15)
        cp = result.contacts[k].points_world.reshape(-1, 3)
        ax.scatter(*cp.T.tolist(), s=6, color=color, marker="x", alpha=0.6)
    if event.truth is not None:
        c = event.truth.contact_point.to(torch.float64)
        ax.scatter(
            [float(c[0])], [float(c[1])], [float(c[2])], s=60, color="red", label="true contact"
        )
        f = event.truth.contact_force.to(torch.float64)
        f = 0.01 * f / max(float(f.norm()), 1e-9)
        ax.quiver(
            float(c[0]),
            float(c[1]),
            float(c[2]),
            float(f[0]),
            float(f[1]),
            float(f[2]),
            color="red",
        )
    # equal aspect
    lims = torch.tensor([ax.get_xlim3d(), ax.get_ylim3d(), ax.get_zlim3d()])
    mid, half = lims.mean(1), (lims[:, 1] - lims[:, 0]).max() / 2
    ax.set_xlim3d(float(mid[0] - half), float(mid[0] + half))
    ax.set_ylim3d(float(mid[1] - half), float(mid[1] + half))
    ax.set_zlim3d(float(mid[2] - half), float(mid[2] + half))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("SCOPE posterior (grey: true poses; x: contact particles)")
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_cpfgrasp(belief: Any, obj: Any, truth: Any, path: str | Path, trial: int = 0) -> Path:
    """The paper's CPFGrasp figure: initial and final contact particles on the object (hand
    frame), coloured by likelihood (rainbow: red low, pink high), and the true contact."""
    plt = _plt()
    if not belief.history:
        raise ValueError("plot_cpfgrasp needs a belief run with CPFConfig(record_history=True)")
    fig = plt.figure(figsize=(11, 5))
    pts = obj.surface_points.to(torch.float64)
    T_eo = truth.T_ee_obj[trial] if truth.T_ee_obj.dim() == 3 else truth.T_ee_obj
    mesh_e = geo.transform_points(T_eo.to(torch.float64), pts)
    c_obj = (
        truth.contact_point_obj[trial]
        if truth.contact_point_obj.dim() == 2
        else truth.contact_point_obj
    )
    c_e = geo.transform_points(T_eo.to(torch.float64), c_obj.to(torch.float64)[None])[0]
    for i, (h, title) in enumerate(((belief.history[0], "initial"), (belief.history[-1], "final"))):
        ax = fig.add_subplot(1, 2, i + 1, projection="3d")
        ax.scatter(*mesh_e.T.tolist(), s=1, color="lightgray", alpha=0.3)
        p = h["points_ee"][trial] if h["points_ee"].dim() == 3 else h["points_ee"]
        lw = h["log_weights"][trial] if h["log_weights"].dim() == 2 else h["log_weights"]
        sc = ax.scatter(*p.T.tolist(), c=lw.exp().tolist(), cmap="gist_rainbow", s=18)
        ax.scatter(
            [float(c_e[0])],
            [float(c_e[1])],
            [float(c_e[2])],
            marker="*",
            s=150,
            color="black",
            label="true contact",
        )
        ax.set_title(f"{title} particles ({len(belief.history)} steps)")
        ax.set_xlabel("x_E (m)")
        ax.set_ylabel("y_E (m)")
        ax.set_zlabel("z_E (m)")
        lims = torch.tensor([ax.get_xlim3d(), ax.get_ylim3d(), ax.get_zlim3d()])
        mid, half = lims.mean(1), (lims[:, 1] - lims[:, 0]).max() / 2
        ax.set_xlim3d(float(mid[0] - half), float(mid[0] + half))
        ax.set_ylim3d(float(mid[1] - half), float(mid[1] + half))
        ax.set_zlim3d(float(mid[2] - half), float(mid[2] + half))
        fig.colorbar(sc, ax=ax, shrink=0.6, label="weight")
        ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
