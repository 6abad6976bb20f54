"""Experiment: the robot-link CPF (:class:`~scope_torch.cpf_robot.RobotCPF`) on simulated
single contacts (``scope-torch eval cpf``).

One module per experiment: :func:`add_parser` registers its command, :func:`run` returns the
result as a dict (the JSON users' scripts read: ``mean_error_cm``, per-link rows, the seed and
options), :func:`format` prints it. The trials come from :mod:`scope_torch.sim.link_contacts`.
"""

from __future__ import annotations

import math
import sys
import time
from typing import Any

import numpy as np
import torch

from ..cpf_robot import RobotCPF, RobotCPFConfig
from ..observer import window_residual
from ..robot import load_robot
from ..sim.link_contacts import residual_series, sample_link_contacts
from ..sim.noise import SensorNoise, WindowConfig
from .common import add_common, command, formatter

__all__ = [
    "EVAL_LINKS",
    "MEASUREMENTS",
    "add_parser",
    "default_eval_config",
    "format",
    "merge",
    "run",
]

#: links of the default evaluation: those with >= 5 joints before them (see
#: :mod:`scope_torch.cpf_robot`: their contacts are observable from the joint torques)
EVAL_LINKS = ("panda_link5", "panda_link6", "panda_link7", "panda_hand")


def _float64(x: Any) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x if x.is_floating_point() else x.to(torch.float64)
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


MEASUREMENTS = ("window", "series", "sample")


def default_eval_config(
    measurement: str = "window", noise: Any = None, window_sigma: str = "sem"
) -> RobotCPFConfig:
    """The filter settings of :func:`run` per measurement model.

    ``"sample"``, and ``"window"`` with ``window_sigma="std"`` (the authors' pipeline: the
    per-sample ``Sigma_m`` with the window mean): :class:`RobotCPFConfig` defaults (their
    tempered likelihood, ``qp_scale`` 10). ``"window"`` (``window_sigma="sem"``) and
    ``"series"``: the measurement's noise is calibrated (the window mean's predicted std, or
    the per-sample std) and the sensor's relative accuracy ``noise.joint_gain_std`` (default
    ``sim.SensorNoise()``: 2 %) enters as ``gain_std``, so the paper's likelihood
    ``exp(-QP / 2)`` is used untempered (``qp_scale`` 1); that posterior is sharper, so the
    first sweep scores 5000 surface samples instead of 2000 (with 2000 it misses the true mode
    in a few trials; docs/proprioception.md).
    """
    if measurement not in MEASUREMENTS:
        raise ValueError(f"measurement must be one of {MEASUREMENTS}, got {measurement!r}")
    if measurement == "sample" or (measurement == "window" and window_sigma == "std"):
        return RobotCPFConfig()
    if noise is None:
        noise = SensorNoise()
    return RobotCPFConfig(qp_scale=1.0, gain_std=float(noise.joint_gain_std), n_init=5000)


def run(
    trials: int = 10,
    seed: int = 0,
    noise_std: Any = None,
    links: tuple[str, ...] = EVAL_LINKS,
    force_range: tuple[float, float] = (5.0, 15.0),
    mu_true: float = 0.5,
    config: RobotCPFConfig | None = None,
    gripper_width: float = 0.08,
    robot: Any = None,
    measurement: str = "window",
    *,
    noise: Any = None,
    window: Any = None,
    noise_process: str = "white",
    window_sigma: str = "sem",
    observer_gain: float = 50.0,
    first: int = 0,
) -> dict[str, Any]:
    """The robot-link CPF on simulated single contacts (one batched run over all trials).

    Each trial: ``q`` uniform within the joint limits (5 cm / 0.05 rad inside), a link drawn
    uniformly from ``links``, a surface point of it drawn uniformly (not buried in another
    link), a push of ``force_range`` newtons inside a cone of ``mu_true`` about the inward
    normal, true residual ``tau = J_c^T f``. Errors are distances from the weighted-mean
    particle (and from the best particle) to the true point.

    ``measurement`` (what the filter sees; docs/proprioception.md):

    - ``"window"`` (default): the simulator's holding-arm measurement. A 1 kHz residual series
      ``[n_steady | n_ramp | n_contact]`` (``window``, default ``sim.WindowConfig()``: 300,
      50, 100 samples) with the per-joint bias, the 2 % gain error and white per-sample noise
      of ``noise`` (default ``sim.SensorNoise()``), reduced with
      :func:`~scope_torch.observer.window_residual`: bias and per-sample std calibrated on the
      steady window (the paper's ``Sigma_m``), the bias-corrected contact-window mean as
      ``gamma``, its predicted std (``window_sigma="sem"``) as ``sigma_tau``;
      ``window_sigma="std"`` passes the per-sample std instead (the paper's ``Sigma_m`` used
      as is, for comparison).
    - ``"series"``: the same series; :meth:`RobotCPF.run_series` makes one update per
      bias-corrected contact-window sample with the per-sample std.
    - ``"sample"``: the old single-sample model, ``gamma = tau + N(0, noise_std^2)``,
      ``sigma_tau = noise_std`` (no bias, no gain error).

    ``config`` defaults to :func:`default_eval_config` of the measurement (window / series:
    ``qp_scale`` 1 and ``gain_std = noise.joint_gain_std``; sample and window with
    ``window_sigma="std"``: the authors' defaults).
    ``sigma_tau_mean`` in the result is the per-joint mean of the ``sigma_tau`` passed (before
    ``gain_std``), ``measurement_error_rms`` the rms of ``gamma - J_c^T f`` over the trials.

    ``noise_std`` (scalar or (n,), N m) replaces ``noise.joint_torque_std``, the per-sample
    white noise (default: the Franka profile 0.18, 0.15, 0.15, 0.12, 0.03, 0.03, 0.03).
    ``noise_process="observer"`` puts that noise on the measured joint torques, which reach
    the residual through the observer's lag (gain ``observer_gain``) instead of on the
    residual itself (the simulator's model, ``"white"``).
    """
    if measurement not in MEASUREMENTS:
        raise ValueError(f"measurement must be one of {MEASUREMENTS}, got {measurement!r}")
    if noise_process not in ("white", "observer"):
        raise ValueError(f"noise_process must be 'white' or 'observer', got {noise_process!r}")
    if window_sigma not in ("sem", "std"):
        raise ValueError(f"window_sigma must be 'sem' or 'std', got {window_sigma!r}")
    robot = robot or load_robot("panda")
    noise = noise or SensorNoise()
    win = window or WindowConfig()
    if win.reduce != "mean":
        raise ValueError(
            "the robot-link CPF evaluation reduces the window by its mean (measurement='sample' "
            "is the single-sample model)"
        )
    if noise_std is None:
        noise_std = noise.joint_torque_std
    cfg = config or default_eval_config(measurement, noise, window_sigma)
    gen = torch.Generator().manual_seed(int(seed) + int(first))
    q, tlinks, x, _nrm, f, tau = sample_link_contacts(
        robot, trials, gen, tuple(links), force_range, mu_true, gripper_width
    )
    sig = _float64(noise_std).expand(robot.n_joints)
    cpf = RobotCPF(cfg)
    if measurement == "sample":
        gamma = tau + sig * torch.randn(tau.shape, generator=gen, dtype=torch.float64)
        sigma_tau = sig.expand_as(gamma)
        t0 = time.perf_counter()
        bel = cpf.run(robot, q, gamma, sig, generator=gen, gripper_width=gripper_width)
    else:
        series, t = residual_series(robot, tau, win, noise, sig, gen, noise_process, observer_gain)
        rw = window_residual(series, win.steady, win.contact, t=t)
        gamma = rw.tau_ext
        t0 = time.perf_counter()
        if measurement == "window":
            sigma_tau = rw.sem if window_sigma == "sem" else rw.std
            bel = cpf.run(robot, q, gamma, sigma_tau, generator=gen, gripper_width=gripper_width)
        else:
            sigma_tau = rw.std
            a, b = win.contact
            bel = cpf.run_series(
                robot,
                q,
                rw.samples,
                rw.std,
                generator=gen,
                t=t[a:b],
                gripper_width=gripper_width,
            )
    elapsed = time.perf_counter() - t0
    meas_err = gamma - tau
    mean_err = (bel.mean_point() - x).norm(dim=-1) * 100
    best_err = (bel.best_point() - x).norm(dim=-1) * 100
    map_link = [bel.link_names[int(i)] for i in bel.map_link()]
    ok = [m == t for m, t in zip(map_link, tlinks, strict=True)]
    return {
        "trials": trials,
        "seed": seed,
        "measurement": measurement,
        "noise_process": noise_process if measurement != "sample" else "white",
        "window": None
        if measurement == "sample"
        else {
            "n_steady": win.n_steady,
            "n_ramp": win.n_ramp,
            "n_contact": win.n_contact,
            "rate_hz": win.rate_hz,
            "sigma": window_sigma if measurement == "window" else "std",
        },
        "noise_std": sig.tolist(),
        "sigma_tau_mean": sigma_tau.mean(0).tolist(),
        "measurement_error_rms": meas_err.square().mean(0).sqrt().tolist(),
        "links": list(links),
        **_error_stats(links, tlinks, mean_err, best_err, ok),
        "spread_cm": float(bel.spread().mean() * 100),
        "per_trial": [
            {
                "link": t,
                "map_link": m,
                "mean_error_cm": float(a),
                "best_error_cm": float(b),
                "force_n": float(fn),
            }
            for t, m, a, b, fn in zip(
                tlinks, map_link, mean_err, best_err, f.norm(dim=-1), strict=True
            )
        ],
        "elapsed_s": elapsed,
        "config": dict(cfg.__dict__),
    }


def _error_stats(
    links, trial_links: list[str], mean_err: torch.Tensor, best_err: torch.Tensor, ok: list[bool]
) -> dict[str, Any]:
    """The error statistics of trials on ``trial_links`` (their mean / best particle's errors in
    cm, whether the MAP link was right), over all and per link of ``links``."""
    per_link: dict[str, float] = {}
    per_link_detail: dict[str, dict[str, float]] = {}
    for ln in links:
        sel = torch.tensor([t == ln for t in trial_links])
        if bool(sel.any()):
            per_link[ln] = float(mean_err[sel].mean())
            per_link_detail[ln] = {
                "trials": int(sel.sum()),
                "mean_error_cm": float(mean_err[sel].mean()),
                "median_error_cm": float(mean_err[sel].median()),
                "best_error_cm": float(best_err[sel].mean()),
                "link_accuracy": float(np.mean([o for o, s in zip(ok, sel, strict=True) if s])),
            }
    return {
        "mean_error_cm": float(mean_err.mean()),
        "median_error_cm": float(mean_err.median()),
        "std_error_cm": float(mean_err.std()) if len(ok) > 1 else 0.0,
        "best_particle_error_cm": float(best_err.mean()),
        "link_accuracy": float(np.mean(ok)),
        "per_link": per_link,
        "per_link_detail": per_link_detail,
    }


def merge(done: list[tuple[int, int, dict[str, Any]]]) -> dict[str, Any]:
    """The chunks ``[(first, trials, result)]`` of one run as that run's result: per-trial
    rows concatenated and the statistics recomputed from them (per link too); the per-joint
    ``sigma_tau_mean`` (a mean) and ``measurement_error_rms`` (an rms) and the spread (a mean)
    over all trials; ``elapsed_s`` summed."""
    out = dict(done[0][2])
    ws = [k for _, k, _ in done]
    n = sum(ws)
    per = [p for _, _, r in done for p in r["per_trial"]]
    mean_err = torch.tensor([p["mean_error_cm"] for p in per], dtype=torch.float64)
    best_err = torch.tensor([p["best_error_cm"] for p in per], dtype=torch.float64)
    ok = [p["map_link"] == p["link"] for p in per]
    stats = _error_stats(out["links"], [p["link"] for p in per], mean_err, best_err, ok)

    def joint_mean(key: str, square: bool = False) -> list[float]:
        cols = zip(*(r[key] for _, _, r in done), strict=True)
        if square:
            return [math.sqrt(sum(w * v * v for w, v in zip(ws, c, strict=True)) / n) for c in cols]
        return [sum(w * v for w, v in zip(ws, c, strict=True)) / n for c in cols]

    out.update(
        trials=n,
        sigma_tau_mean=joint_mean("sigma_tau_mean"),
        measurement_error_rms=joint_mean("measurement_error_rms", square=True),
        **stats,
        spread_cm=sum(w * r["spread_cm"] for w, (_, _, r) in zip(ws, done, strict=True)) / n,
        per_trial=per,
        elapsed_s=sum(r["elapsed_s"] for _, _, r in done),
    )
    return out


def format(res: dict[str, Any]) -> str:  # noqa: A001 - the experiments' common interface
    """A text table of :func:`run`'s result."""
    ns = res["noise_std"]
    noise = f"{ns[0]:.3g}" if len(set(ns)) == 1 else "(" + ", ".join(f"{v:.3g}" for v in ns) + ")"
    meas = res.get("measurement", "sample")
    if meas == "sample":
        how = "one residual sample"
    else:
        w = res["window"]
        how = (
            f"{w['n_contact']}-sample contact window at {w['rate_hz']:g} Hz, "
            + ("mean, sigma " + w["sigma"] if meas == "window" else "one update per sample")
            + f", {res['noise_process']} noise"
        )
    lines = [
        f"CPF on the robot's links ({res['trials']} trials, seed {res['seed']}, joint torque "
        f"noise {noise} N m per sample; {meas}: {how})",
        f"{'link':16s}{'trials':>7s}{'mean (cm)':>11s}{'median':>9s}{'best':>8s}{'link ok':>9s}",
    ]
    for ln, d in res["per_link_detail"].items():
        lines.append(
            f"{ln:16s}{d['trials']:7d}{d['mean_error_cm']:11.2f}{d['median_error_cm']:9.2f}"
            f"{d['best_error_cm']:8.2f}{100 * d['link_accuracy']:8.0f}%"
        )
    lines.append(
        f"{'all':16s}{res['trials']:7d}{res['mean_error_cm']:11.2f}{res['median_error_cm']:9.2f}"
        f"{res['best_particle_error_cm']:8.2f}{100 * res['link_accuracy']:8.0f}%"
    )
    lines.append(
        f"particle spread {res['spread_cm']:.2f} cm; time {res['elapsed_s']:.2f} s for all trials"
    )
    return "\n".join(lines)


def add_parser(subparsers: Any) -> Any:
    """Register ``cpf`` (this experiment) on an argparse ``subparsers``; returns the parser,
    whose ``func`` runs it (``scope-torch eval cpf`` takes the same options)."""
    s = subparsers.add_parser(
        "cpf",
        help="the robot-link CPF on simulated single contacts",
        description=__doc__,
        formatter_class=formatter(),
    )
    add_common(s)
    s.add_argument(
        "--measurement",
        choices=list(MEASUREMENTS),
        default="window",
        help="what the filter sees: a contact window's mean, one update per window sample, or "
        "one residual sample (the old model)",
    )
    s.add_argument(
        "--noise-process",
        choices=["white", "observer"],
        default="white",
        help="white noise on the residual (the simulator's), or on the measured torques "
        "through the observer's lag",
    )
    s.set_defaults(func=_cmd)
    return s


def _cmd(args: Any) -> int:
    kw = dict(
        trials=args.trials,
        seed=args.seed,
        measurement=args.measurement,
        noise_process=args.noise_process,
    )
    return command(args, sys.modules[__name__], kw)
