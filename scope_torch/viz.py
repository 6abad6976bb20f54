"""Figures (matplotlib, headless): SCOPE convergence and the posterior in 3D."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch

from . import geometry as geo

__all__ = [
    "particle_errors",
    "plot_convergence",
    "plot_posterior",
    "plot_cpfgrasp",
    "plot_results",
    "plot_pose_samples",
    "plot_rows",
    "plot_saturation",
    "plot_scaling",
    "plot_touch_sequence",
    "plot_touches",
    "true_xzt",
    "weighted_quantiles",
    "xzt_errors",
]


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


#: the shaded band of an error's convergence: these weighted quantiles (95 % of the weight)
BAND = (0.025, 0.975)


def weighted_quantiles(x: torch.Tensor, w: torch.Tensor, q: Any) -> torch.Tensor:
    """Weighted quantiles ``(len(q),)`` of the values ``x (N,)`` with weights ``w (N,) >= 0``
    (normalised here): the inverse of the weighted distribution function, for each ``q`` the
    smallest value whose cumulative weight reaches it (equal weights: numpy's
    ``method="inverted_cdf"``). Values of negligible weight do not move the quantiles, and
    quantiles of values >= 0 are >= 0, unlike a mean minus two sd."""
    x = torch.as_tensor(x, dtype=torch.float64).reshape(-1)
    w = torch.as_tensor(w, dtype=torch.float64).reshape(-1)
    if x.shape != w.shape or x.numel() == 0:
        raise ValueError(
            f"x and w must be (N,) with N >= 1, got {tuple(x.shape)} and {tuple(w.shape)}"
        )
    if not bool((w >= 0).all()) or not float(w.sum()) > 0:
        raise ValueError("w must be >= 0 with a positive sum")
    qt = torch.as_tensor(q, dtype=torch.float64).reshape(-1)
    if not bool(((qt >= 0) & (qt <= 1)).all()):
        raise ValueError(f"q must lie in [0, 1], got {qt.tolist()}")
    order = x.argsort()
    cw = (w[order] / w.sum()).cumsum(0)
    i = torch.searchsorted(cw, qt).clamp(max=x.numel() - 1)
    return x[order][i]


def plot_convergence(result: Any, truth: Any, path: str | Path) -> Path:
    """The paper's convergence plot for one trial: per SCOPE iteration each object's error over
    the kept pose pairs, the weighted median as a line and the weighted 2.5-97.5 % quantiles
    (:data:`BAND`) shaded; errors are >= 0, so are the bands. A star after the last iteration:
    the error of the result's estimate (the posterior mean where the several-touch search's
    chains ran, which the filter's iterations do not show). ``truth``: anything with
    ``T_ee_obj = {"poker", "tool"}`` (a GroundTruth, a touch rig's truth)."""
    from .metrics import pose_errors

    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    its = list(range(1, len(result.history) + 1))
    err = pose_errors(result, truth.T_ee_obj)
    for ax, unit in zip(axes, ("trans", "rot"), strict=True):
        for k, color in (("poker", "tab:blue"), ("tool", "tab:orange")):
            qs = []
            for h in result.history:
                tr, rt = particle_errors(h[f"xzt_{k}"], result.nominal[k], truth.T_ee_obj[k])
                e = tr if unit == "trans" else rt
                qs.append(weighted_quantiles(e, h["weights"], (BAND[0], 0.5, BAND[1])))
            lo, med, hi = torch.stack(qs, -1).clamp(min=0)
            ax.plot(its, med.tolist(), color=color, label=k)
            ax.fill_between(its, lo.tolist(), hi.tolist(), color=color, alpha=0.2)
            e_est = float(err[k]["trans_cm" if unit == "trans" else "rot_deg"])
            ax.plot([its[-1] + 1], [e_est], "*", color=color, ms=11)
        ax.set_xticks(its + [its[-1] + 1])
        ax.set_xticklabels([str(i) for i in its] + ["est."])
        ax.set_xlabel("SCOPE iteration (est.: the result's estimate)")
        ax.set_ylabel("translation error (cm)" if unit == "trans" else "rotation error (deg)")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(
        f"SCOPE convergence ({len(result.events) or 1} touch(es)): weighted median error of the "
        "kept pairs, 2.5-97.5 % weighted quantiles shaded",
        fontsize=10,
    )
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


# ---------------------------------------------------------------------------------------------
# the paper's results figures (batched results), table summaries, benchmark scaling
# ---------------------------------------------------------------------------------------------
_COLORS = {"poker": "tab:blue", "tool": "tab:orange"}
_LABELS = {"poker": "poker", "tool": "tool (wrench)"}


def _take(t: torch.Tensor, trial: int | None, batch_dims: int) -> torch.Tensor:
    """Select one trial of a batched tensor (``batch_dims`` = its dims without the batch)."""
    return t if trial is None or t.dim() == batch_dims else t[trial]


def true_xzt(result: Any, truth: Any, k: str) -> torch.Tensor:
    """``(..., 3)`` the true in-hand pose of object ``k`` in the particles' parametrisation."""
    nom = result.nominal[k].to(torch.float64)
    T = truth.T_ee_obj[k].to(torch.float64)
    return geo.matrix_to_se2(T @ torch.linalg.inv(nom))


def xzt_errors(xzt: torch.Tensor, xzt_true: torch.Tensor) -> torch.Tensor:
    """Signed errors ``(..., N, 3)`` of particles against the truth ``(..., 3)``: x and z in cm,
    theta in degrees (wrapped)."""
    d = xzt.to(torch.float64) - xzt_true.to(torch.float64)[..., None, :]
    return torch.stack(
        (100 * d[..., 0], 100 * d[..., 1], torch.rad2deg(geo.wrap_angle(d[..., 2]))), -1
    )


def _weighted_stats(e: torch.Tensor, w: torch.Tensor) -> tuple[float, float]:
    w = w / w.sum()
    m = (w * e).sum()
    s = (w * (e - m) ** 2).sum().sqrt()
    return float(m), float(s)


def _iterations(result: Any, init: dict[str, torch.Tensor] | None, k: str, trial: int | None):
    """(label, xzt (N, 3), weights (N,)) per iteration, the initial particles first if known."""
    out = []
    if init is not None and k in init:
        x0 = _take(init[k], trial, 2)
        out.append((0, x0, torch.full(x0.shape[:-1], 1.0 / x0.shape[-2], dtype=x0.dtype)))
    for i, h in enumerate(result.history, start=1):
        out.append((i, _take(h[f"xzt_{k}"], trial, 2), _take(h["weights"], trial, 1)))
    return out


def plot_results(
    result: Any,
    truth: Any,
    path: str | Path,
    trial: int = 0,
    init: dict[str, torch.Tensor] | None = None,
) -> Path:
    """The paper's results figure for a batched SCOPE run over several trials.

    Top: weighted median translation and rotation error per iteration with the weighted
    2.5-97.5 % quantiles shaded (errors are >= 0, so are the bands), for both objects, of trial
    ``trial``. Bottom: the signed error in ``[x, z, theta]_E`` of every
    pose particle per iteration (dots; line: weighted mean; band: +-2 sigma) with the initial
    distribution (the spread of the initial particles) shaded in grey. Right: L_C against the
    translation error of each kept pose pair after SCOPE, over all trials.

    ``init``: ``{"poker": (B, N_opp, 3), "tool": ...}`` the initial particles (iteration 0);
    without it the plots start at iteration 1.
    """
    plt = _plt()
    from matplotlib.gridspec import GridSpec, GridSpecFromSubplotSpec

    batched = result.history[0]["weights"].dim() == 2
    tr = trial if batched else None
    fig = plt.figure(figsize=(17, 10.5))
    outer = GridSpec(1, 2, width_ratios=[3.2, 1.1], figure=fig, wspace=0.22)
    left = GridSpecFromSubplotSpec(3, 6, subplot_spec=outer[0], hspace=0.5, wspace=0.9)
    right = GridSpecFromSubplotSpec(2, 1, subplot_spec=outer[1], hspace=0.35)
    truth_t = truth if tr is None else truth[tr]
    xzt_true = {k: true_xzt(result, truth_t, k) for k in ("poker", "tool")}

    # top: convergence of the errors with +-2 sigma
    for col, (unit, ylabel) in enumerate(
        (("trans", "translation error (cm)"), ("rot", "rotation error (deg)"))
    ):
        ax = fig.add_subplot(left[0, 3 * col : 3 * col + 3])
        for k in ("poker", "tool"):
            its, qs = [], []
            for i, x, w in _iterations(result, init, k, tr):
                t_err, r_err = particle_errors(x, result.nominal[k], truth_t.T_ee_obj[k])
                e = t_err if unit == "trans" else r_err
                qs.append(weighted_quantiles(e, w, (BAND[0], 0.5, BAND[1])))
                its.append(i)
            lo, med, hi = torch.stack(qs, -1).clamp(min=0)
            ax.plot(its, med.tolist(), color=_COLORS[k], marker="o", ms=3, label=_LABELS[k])
            ax.fill_between(its, lo.tolist(), hi.tolist(), color=_COLORS[k], alpha=0.2)
        ax.set_xlabel("SCOPE iteration (0: initial particles)" if init else "SCOPE iteration")
        ax.set_ylabel(ylabel)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=9)
        ax.set_title(
            f"weighted median error, 2.5-97.5 % quantiles (trial {trial})",
            fontsize=10,
        )

    # bottom: per-component signed errors with the initial distribution in grey
    names = ("x_E error (cm)", "z_E error (cm)", "theta error (deg)")
    for row, k in enumerate(("poker", "tool"), start=1):
        iters = _iterations(result, init, k, tr)
        errs = [(i, xzt_errors(x, xzt_true[k]), w) for i, x, w in iters]
        for c in range(3):
            ax = fig.add_subplot(left[row, 2 * c : 2 * c + 2])
            e0 = errs[0][1][..., c]
            its = [i for i, _, _ in errs]
            ax.axhspan(
                float(e0.min()),
                float(e0.max()),
                color="0.85",
                zorder=0,
                label="initial distribution",
            )
            for i, e, _ in errs:
                ax.scatter(
                    [i] * e.shape[-2],
                    e[..., c].tolist(),
                    s=5,
                    color=_COLORS[k],
                    alpha=0.35,
                    zorder=2,
                )
            stats = [_weighted_stats(e[..., c], w) for _, e, w in errs]
            m = torch.tensor([s[0] for s in stats])
            s = torch.tensor([s[1] for s in stats])
            ax.plot(its, m.tolist(), color=_COLORS[k], lw=1.8, zorder=3, label="weighted mean")
            ax.fill_between(
                its,
                (m - 2 * s).tolist(),
                (m + 2 * s).tolist(),
                color=_COLORS[k],
                alpha=0.2,
                zorder=1,
            )
            ax.axhline(0.0, color="k", lw=0.8, zorder=1)
            ax.set_title(f"{_LABELS[k]}: {names[c]}", fontsize=10)
            ax.set_xlabel("iteration")
            ax.grid(alpha=0.3)
            if c == 0:
                ax.legend(fontsize=7, loc="upper right")

    # right: L_C vs translation error after SCOPE, all trials
    last = result.history[-1]
    for row, k in enumerate(("poker", "tool")):
        ax = fig.add_subplot(right[row])
        if "contact" not in last:
            ax.text(
                0.5,
                0.5,
                "L_C not in this run's losses",
                ha="center",
                va="center",
                transform=ax.transAxes,
            )
            ax.set_axis_off()
            continue
        lc = last["contact"].to(torch.float64) * 1000  # mm
        t_err, _ = particle_errors(last[f"xzt_{k}"], result.nominal[k], truth.T_ee_obj[k])
        lc2, te2 = (lc, t_err) if batched else (lc[None], t_err[None])
        cmap = plt.get_cmap("tab10")
        for b in range(lc2.shape[0]):
            ax.scatter(
                te2[b].tolist(),
                lc2[b].tolist(),
                s=14,
                color=cmap(b % 10),
                alpha=0.7,
                label=f"trial {b}" if lc2.shape[0] <= 10 else None,
            )
        ax.set_xlabel(f"{_LABELS[k]} translation error (cm)")
        ax.set_ylabel("L_C of the kept pair (mm)")
        ax.set_title(
            f"L_C vs {k} translation error after SCOPE\n"
            f"({lc2.shape[0]} trials x {lc2.shape[1]} kept pairs)",
            fontsize=10,
        )
        ax.grid(alpha=0.3)
        if row == 0 and lc2.shape[0] <= 10:
            ax.legend(fontsize=7, ncol=2)
    fig.suptitle(
        "SCOPE on the simulated rig: convergence, [x, z, theta]_E errors, L_C vs error", fontsize=13
    )
    path = Path(path)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return path


def _silhouette_lines(obj: Any, nominal: torch.Tensor, cell: float = 0.0005) -> list[Any]:
    """Outline(s) of the object's projection onto the hand plane (x-z of E) at the nominal grasp,
    as a list of ``(M, 2)`` arrays of (x, z) in metres: the zero level of
    ``min_y sdf`` on a grid (y sampled across the object's extent)."""
    import contourpy
    import numpy as np

    T = nominal.to(torch.float64)
    pts_e = geo.transform_points(T, obj.surface_points.to(torch.float64).cpu())
    lo, hi = pts_e.amin(0) - 0.003, pts_e.amax(0) + 0.003
    xs = torch.arange(float(lo[0]), float(hi[0]) + cell, cell, dtype=torch.float64)
    zs = torch.arange(float(lo[2]), float(hi[2]) + cell, cell, dtype=torch.float64)
    ys = torch.linspace(float(lo[1]) + 0.003, float(hi[1]) - 0.003, 7, dtype=torch.float64)
    X, Y, Z = torch.meshgrid(xs, ys, zs, indexing="ij")
    p = torch.stack((X, Y, Z), -1).reshape(-1, 3)
    p_obj = geo.transform_points(geo.invert(T), p)
    obj_cpu = obj if str(getattr(obj, "device", "cpu")) == "cpu" else obj.to(device="cpu")
    d, _ = obj_cpu.sdf(p_obj, compute_grad=False)
    dmin = d.reshape(len(xs), len(ys), len(zs)).amin(1)
    gen = contourpy.contour_generator(
        np.asarray(xs), np.asarray(zs), np.asarray(dmin.T), line_type="Separate"
    )
    return [ln for ln in gen.lines(0.0) if len(ln) > 2]


def plot_pose_samples(
    result: Any,
    event: Any,
    path: str | Path,
    init: dict[str, torch.Tensor] | None = None,
    trial: int = 0,
) -> Path:
    """The paper's first figure: pose particles of both objects drawn as object outlines in
    their hand planes (x-z of each E), from the initial distribution (left) and after the last
    SCOPE iteration (right, coloured by weight); the true pose in black, the finger pad (18 mm
    square at E's origin) in grey, the true contact point as a red star.

    ``init``: the initial particles ``{"poker": (B, N_opp, 3), ...}``; without it the left
    column shows the first iteration's kept pairs.
    """
    plt = _plt()
    from matplotlib.patches import Rectangle

    batched = result.history[0]["weights"].dim() == 2
    tr = trial if batched else None
    ev = event[tr] if tr is not None and len(event.batch_shape) else event
    fig, axes = plt.subplots(2, 2, figsize=(12, 10.5))
    cmap = plt.get_cmap("plasma_r")
    for row, k in enumerate(("poker", "tool")):
        m = getattr(ev, k)
        nominal = result.nominal[k].to(torch.float64)
        lines = _silhouette_lines(m.object, nominal)
        if init is not None:
            first = (_take(init[k], tr, 2), None, "initial distribution (samples)")
        else:
            h0 = result.history[0]
            first = (_take(h0[f"xzt_{k}"], tr, 2), _take(h0["weights"], tr, 1), "iteration 1")
        hl = result.history[-1]
        last = (
            _take(hl[f"xzt_{k}"], tr, 2),
            _take(hl["weights"], tr, 1),
            f"after {len(result.history)} SCOPE iterations",
        )
        x_true = true_xzt(result, ev.truth, k)
        c_e = geo.transform_points(
            geo.invert(m.T_world_ee.to(torch.float64)),
            ev.truth.contact_point.to(torch.float64)[None],
        )[0]
        for col, (xzt, w, title) in enumerate((first, last)):
            ax = axes[row, col]
            xzt = xzt.to(torch.float64)
            wn = None if w is None else (w / w.max()).tolist()
            for i in range(xzt.shape[0]):
                T = geo.se2_to_matrix(xzt[i])
                color = "tab:blue" if wn is None else cmap(0.3 + 0.7 * wn[i])
                alpha = 0.55 if wn is None else 0.3 + 0.6 * wn[i]
                for ln in lines:
                    q = torch.tensor(ln, dtype=torch.float64)
                    p3 = torch.stack((q[:, 0], torch.zeros(len(q), dtype=q.dtype), q[:, 1]), -1)
                    pe = geo.transform_points(T, p3)
                    ax.plot(
                        (100 * pe[:, 0]).tolist(),
                        (100 * pe[:, 2]).tolist(),
                        color=color,
                        lw=1.0,
                        alpha=alpha,
                    )
            Tt = geo.se2_to_matrix(x_true)
            for j, ln in enumerate(lines):
                q = torch.tensor(ln, dtype=torch.float64)
                p3 = torch.stack((q[:, 0], torch.zeros(len(q), dtype=q.dtype), q[:, 1]), -1)
                pe = geo.transform_points(Tt, p3)
                ax.plot(
                    (100 * pe[:, 0]).tolist(),
                    (100 * pe[:, 2]).tolist(),
                    color="black",
                    lw=2.2,
                    label="true pose" if j == 0 else None,
                )
            ax.add_patch(
                Rectangle(
                    (-0.9, -0.9), 1.8, 1.8, color="0.5", alpha=0.6, label="finger pad (18 mm)"
                )
            )
            ax.scatter(
                [100 * float(c_e[0])],
                [100 * float(c_e[2])],
                marker="*",
                s=220,
                color="red",
                zorder=5,
                label="true contact",
            )
            ax.set_aspect("equal")
            ax.grid(alpha=0.3)
            ax.set_xlabel("x_E (cm)")
            ax.set_ylabel("z_E (cm)")
            ax.set_title(f"{_LABELS[k]}: {title}", fontsize=11)
            if col == 0:
                ax.legend(fontsize=8, loc="best")
        # same limits on both columns of a row
        xl = [min(a.get_xlim()[0] for a in axes[row]), max(a.get_xlim()[1] for a in axes[row])]
        yl = [min(a.get_ylim()[0] for a in axes[row]), max(a.get_ylim()[1] for a in axes[row])]
        for a in axes[row]:
            a.set_xlim(*xl)
            a.set_ylim(*yl)
    trial_txt = f"trial {trial}" if tr is not None else "one trial"
    fig.suptitle(
        f"Pose particles in the hand planes, {trial_txt} (outlines; right: darker and "
        "more opaque = higher weight)",
        fontsize=12,
    )
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


_COLS = (
    ("poker_trans_cm", "poker translation (cm)"),
    ("poker_rot_deg", "poker rotation (deg)"),
    ("tool_trans_cm", "tool translation (cm)"),
    ("tool_rot_deg", "tool rotation (deg)"),
)


def plot_rows(rows: list[dict[str, Any]], labels: list[str], path: str | Path, title: str) -> Path:
    """Table rows (ablation / sweep) as grouped bars: ours (mean +- std over trials) beside the
    paper's (mean +- std, real robot), one panel per column and one for E_agg."""
    plt = _plt()
    import numpy as np

    fig, axs = plt.subplots(2, 3, figsize=(15, 8.5))
    axes = axs.reshape(-1)
    x = np.arange(len(rows))
    wbar = 0.38
    for ax, (col, name) in zip(axes[:4], _COLS, strict=True):
        ours = [r[col]["mean"] for r in rows]
        ours_s = [r[col]["std"] for r in rows]
        ax.bar(
            x - wbar / 2,
            ours,
            wbar,
            yerr=ours_s,
            capsize=3,
            color="tab:green",
            label="scope_torch (simulator)",
        )
        if any("paper" in r for r in rows):
            pm = [r.get("paper", {}).get(col, np.nan) for r in rows]
            ps = [r.get("paper_std", {}).get(col, 0.0) for r in rows]
            ax.bar(
                x + wbar / 2, pm, wbar, yerr=ps, capsize=3, color="0.6", label="paper (real robot)"
            )
        ax.set_title(name, fontsize=10)
        ax.set_xticks(x)
        ax.set_xticklabels(labels, rotation=40, ha="right", fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    ax = axes[4]
    ax.bar(
        x - wbar / 2,
        [r["e_agg"] for r in rows],
        wbar,
        color="tab:green",
        label="scope_torch (simulator)",
    )
    if any("paper" in r for r in rows):
        ax.bar(
            x + wbar / 2,
            [r.get("paper", {}).get("e_agg", np.nan) for r in rows],
            wbar,
            color="0.6",
            label="paper (real robot)",
        )
    ax.set_title("E_agg (of the means)", fontsize=10)
    ax.set_xticks(x)
    ax.set_xticklabels(labels, rotation=40, ha="right", fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    handles, names = axes[0].get_legend_handles_labels()
    axes[5].set_axis_off()
    axes[5].legend(
        handles, names, loc="center", fontsize=11, title="bars: mean; whiskers: std over trials"
    )
    fig.suptitle(title, fontsize=12)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_saturation(rows: list[dict[str, Any]], path: str | Path, title: str = "") -> Path:
    """Sweep rows over N_clp and N_opp: E_agg (mean, with the std of the per-trial E_agg) against
    N_clp for each N_opp, and against N_opp for each N_clp (log2 axes)."""
    plt = _plt()
    import numpy as np

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6))
    for ax, (xkey, gkey) in zip(axes, (("n_clp", "n_opp"), ("n_opp", "n_clp")), strict=True):
        groups = sorted({r[gkey] for r in rows})
        xs_all: set[int] = set()
        for g in groups:
            sel = sorted((r for r in rows if r[gkey] == g), key=lambda r: r[xkey])
            if len(sel) < 2:
                continue
            xs = [r[xkey] for r in sel]
            xs_all.update(xs)
            ys = [r["e_agg"] for r in sel]
            es = [
                float(np.std(r.get("e_agg_per_trial", [0.0]), ddof=1))
                if len(r.get("e_agg_per_trial", [])) > 1
                else 0.0
                for r in sel
            ]
            line = ax.errorbar(xs, ys, yerr=es, marker="o", capsize=3, label=f"{gkey} = {g}")
            color = line.lines[0].get_color()
            pp = [(r[xkey], r["paper"]["e_agg"]) for r in sel if "paper" in r]
            if pp:
                ax.scatter(
                    *zip(*pp, strict=True),
                    marker="x",
                    color=color,
                    s=60,
                    zorder=5,
                    label=f"paper, {gkey} = {g}",
                )
        ax.set_xscale("log", base=2)
        ax.set_xticks(sorted(xs_all))
        ax.set_xticklabels([str(v) for v in sorted(xs_all)])
        ax.minorticks_off()
        ax.set_xlabel(xkey.replace("n_", "N_"))
        ax.set_ylabel("E_agg (bars: std of per-trial E_agg)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.suptitle(title or "Where accuracy saturates: E_agg over N_clp and N_opp", fontsize=12)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_scaling(scaling: dict[str, Any], path: str | Path) -> Path:
    """Benchmark scaling (``scope_torch.experiments.bench``): trial time against N_opp and
    N_clp on log-log axes, total and split into CPFGrasp and pair-loss time, with the fitted
    exponents."""
    plt = _plt()

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6))
    for ax, key in zip(axes, ("n_opp", "n_clp"), strict=True):
        sw = scaling.get(key)
        if not sw:
            ax.set_axis_off()
            continue
        n = sw["values"]
        for part, style, lab in (
            ("total_s", "-o", "trial"),
            ("cpf_s", "--s", "CPFGrasp"),
            ("pair_s", ":^", "pair losses"),
        ):
            ax.plot(n, sw[part], style, label=f"{lab} (slope {sw['exponent'][part]:.2f})")
        # guide lines through the last point of the part they describe
        rp, rc = sw["pair_s"][-1], sw["cpf_s"][-1]
        ax.plot(
            n,
            [rp * (v / n[-1]) ** 2 for v in n],
            color="0.55",
            lw=0.9,
            label="slope 2 (N^2 pair cost)",
        )
        ax.plot(n, [rc * (v / n[-1]) for v in n], color="0.8", lw=0.9, label="slope 1")
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xticks(n)
        ax.set_xticklabels([str(v) for v in n])
        ax.minorticks_off()
        fixed = sw["fixed"]
        ax.set_xlabel(
            key.replace("n_", "N_") + f"  ({', '.join(f'{a}={b}' for a, b in fixed.items())})"
        )
        ax.set_ylabel("seconds per trial")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.suptitle(f"SCOPE trial time scaling ({scaling.get('threads', '?')} thread(s))", fontsize=12)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_touches(res: dict[str, Any], path: str | Path) -> Path:
    """E_agg (mean +- standard error over trials) after each touch, one line per policy, and
    the share of trials in the right mode (``scope-torch eval touches``)."""
    plt = _plt()
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2))
    for policy, r in res["policies"].items():
        rows = r["per_touch"]
        k = [row["k"] for row in rows]
        ax.errorbar(
            k,
            [row["e_agg"] for row in rows],
            yerr=[row["e_agg_sem"] for row in rows],
            marker="o",
            capsize=4,
            label=policy,
        )
        bx.plot(k, [row["right_mode"] for row in rows], marker="o", label=policy)
    ax.set_xlabel("touches")
    ax.set_ylabel("E_agg (mean +- s.e.)")
    ax.axhline(3.20, color="0.6", ls="--", lw=1, label="paper, one touch (real robot)")
    ax.set_xticks(range(1, res["touches"] + 1))
    ax.legend(fontsize=8)
    bx.set_xlabel("touches")
    bx.set_ylabel("share of trials in the right mode")
    bx.set_ylim(0, 1.02)
    bx.set_xticks(range(1, res["touches"] + 1))
    bx.legend(fontsize=8)
    fig.suptitle(
        f"SCOPE with memory on the touch rig ({res['trials']} trials, seed {res['seed']})",
        fontsize=10,
    )
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _outline_cm(lines: list[Any], xzt: torch.Tensor) -> list[tuple[list[float], list[float]]]:
    """The hand-plane outlines ``lines`` (nominal grasp, m) moved by the pose ``xzt``: (x, z)
    lists in cm."""
    T = geo.se2_to_matrix(xzt.to(torch.float64))
    out = []
    for ln in lines:
        q = torch.tensor(ln, dtype=torch.float64)
        p3 = torch.stack((q[:, 0], torch.zeros(len(q), dtype=q.dtype), q[:, 1]), -1)
        pe = 100 * geo.transform_points(T, p3)
        out.append((pe[:, 0].tolist(), pe[:, 2].tolist()))
    return out


#: the drawn approach of a poke: its last this many cm before the target (projected)
POKE_ARROW_CM = 2.5


def plot_touch_sequence(
    results: list[Any],
    truth_T_ee_obj: dict[str, torch.Tensor],
    chosen: list[Any],
    path: str | Path,
    aimed_at: list[torch.Tensor | None] | None = None,
) -> Path:
    """Several touches of one trial, a row per touch: the kept pose pairs of both objects drawn
    as outlines in their hand planes (coloured by weight, as the paper's first figure), the true
    pose in black, and on the tool's plane the poke of that touch (``chosen[k]``: a single
    TouchCandidates entry, e.g. the rig's first poke, a planned one; None draws none): its
    target (red star) and the last :data:`POKE_ARROW_CM` cm of its approach projected onto the
    plane (red arrow; a poke along the plane's normal shows as a ring around the star), the
    earlier touches' targets as grey circles. ``aimed_at[k]``: the tool pose ``(x, z,
    theta)`` the poke was aimed at (the nominal grasp's zeros for the rig's pokes, the belief
    mean before the touch for a planned one), drawn dashed. Each column's limits hold
    everything drawn in it, outlines, targets and arrows of every row; the titles give the
    touch's errors and E_agg."""
    from .metrics import pose_errors

    plt = _plt()
    n = len(results)
    if n == 0 or len(chosen) != n:
        raise ValueError(
            f"plot_touch_sequence needs one chosen poke (or None) per result, got {len(chosen)} "
            f"for {n} results"
        )
    if aimed_at is not None and len(aimed_at) != n:
        raise ValueError(
            f"aimed_at needs one pose (or None) per result, got {len(aimed_at)} for {n} results"
        )
    cmap = plt.get_cmap("plasma_r")
    objs = ("poker", "tool")
    ev0 = results[0].events[0]
    lines = {k: _silhouette_lines(getattr(ev0, k).object, results[0].nominal[k]) for k in objs}
    # what each panel draws, in cm, so that the limits can hold all of it
    panels: list[dict[str, Any]] = []
    xs: dict[str, list[float]] = {k: [] for k in objs}
    zs: dict[str, list[float]] = {k: [] for k in objs}
    for res in results:
        row = {}
        for k in objs:
            p = res.poses[k]
            w = (p.weights / p.weights.max()).tolist()
            pairs = [(_outline_cm(lines[k], p.xzt[i]), w[i]) for i in range(p.xzt.shape[-2])]
            x_true = geo.matrix_to_se2(
                truth_T_ee_obj[k].to(torch.float64)
                @ torch.linalg.inv(res.nominal[k].to(torch.float64))
            )
            true = _outline_cm(lines[k], x_true)
            for segs in [o for o, _ in pairs] + [true]:
                for x, z in segs:
                    xs[k] += [min(x), max(x)]
                    zs[k] += [min(z), max(z)]
            row[k] = {"pairs": pairs, "true": true, "aimed": []}
        panels.append(row)
    for r, a in enumerate(aimed_at or []):
        if a is not None:
            panels[r]["tool"]["aimed"] = _outline_cm(lines["tool"], torch.as_tensor(a))
            for x, z in panels[r]["tool"]["aimed"]:
                xs["tool"] += [min(x), max(x)]
                zs["tool"] += [min(z), max(z)]
    pokes = []
    for c in chosen:
        if c is None:
            pokes.append(None)
            continue
        t = 100 * c.target_ee.to(torch.float64).reshape(3)
        d = c.direction_ee.to(torch.float64).reshape(3)
        tail = t - POKE_ARROW_CM * d
        pokes.append(((float(t[0]), float(t[2])), (float(tail[0]), float(tail[2]))))
        xs["tool"] += [float(t[0]), float(tail[0])]
        zs["tool"] += [float(t[2]), float(tail[2])]
    pad = 0.6  # cm: the star's and the arrow head's size
    lim = {
        k: ((min(xs[k]) - pad, max(xs[k]) + pad), (min(zs[k]) - pad, max(zs[k]) + pad))
        for k in objs
    }
    span = {k: (lim[k][0][1] - lim[k][0][0], lim[k][1][1] - lim[k][1][0]) for k in objs}
    # each column as wide as its limits at the row's height (equal aspect in each panel)
    ratios = [max(span[k][0] / span[k][1], 0.45) for k in objs]
    row_in = 3.4
    fig, axes = plt.subplots(
        n,
        2,
        figsize=(max(8.0, row_in * sum(ratios) + 2.0), row_in * n + 0.8),
        squeeze=False,
        gridspec_kw={"width_ratios": ratios},
        layout="compressed",  # equal-aspect panels without the gaps around them
    )
    for r, res in enumerate(results):
        err = pose_errors(res, truth_T_ee_obj)
        miss = bool(torch.as_tensor(res.events[-1].miss))
        for col, k in enumerate(objs):
            ax = axes[r, col]
            for segs, w in panels[r][k]["pairs"]:
                for x, z in segs:
                    ax.plot(x, z, color=cmap(0.3 + 0.7 * w), alpha=0.3 + 0.6 * w, lw=1.0)
            for x, z in panels[r][k]["true"]:
                ax.plot(x, z, color="k", lw=1.8)
            for x, z in panels[r][k]["aimed"]:
                ax.plot(x, z, color="tab:red", lw=1.0, ls="--", alpha=0.8)
            what = ""
            if k == "tool":
                for j in range(r):
                    if pokes[j] is not None:
                        (tx, tz), _ = pokes[j]
                        ax.plot(tx, tz, "o", mfc="none", mec="0.45", ms=7, zorder=4)
                if pokes[r] is not None:
                    (tx, tz), (ux, uz) = pokes[r]
                    ax.annotate(
                        "",
                        xy=(tx, tz),
                        xytext=(ux, uz),
                        arrowprops={"arrowstyle": "->", "color": "tab:red", "lw": 1.5},
                        annotation_clip=False,
                    )
                    if math.hypot(tx - ux, tz - uz) < 0.3 * POKE_ARROW_CM:  # along y_E
                        ax.plot(tx, tz, "o", mfc="none", mec="tab:red", ms=14, zorder=5)
                    ax.plot(tx, tz, "*", color="tab:red", ms=11, zorder=6)
                    what = f"{chosen[r].part} poke, "
            ax.set_xlim(*lim[k][0])
            ax.set_ylim(*lim[k][1])
            ax.set_aspect("equal")
            title = f"{k} {err[k]['trans_cm']:.2f} cm / {err[k]['rot_deg']:.1f} deg"
            if k == "tool":
                title = (
                    f"touch {r + 1}{' (missed)' if miss else ''}: {what}{title}; "
                    f"E_agg {float(err['e_agg']):.2f}"
                )
            ax.set_title(title, fontsize=9)
            ax.set_xlabel("x_E (cm)")
            ax.set_ylabel("z_E (cm)")
            ax.grid(alpha=0.3)
    fig.suptitle(
        "Kept pose pairs after each touch (darker: higher weight), the truth in black;\nthe "
        f"touch's poke in red: target (star), approach (arrow: its last {POKE_ARROW_CM:g} cm, "
        "projected),\nthe tool pose it was aimed at (dashed); the earlier targets in grey",
        fontsize=9,
    )
    out = Path(path)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
