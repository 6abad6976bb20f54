"""The authors' way, for ``scope-torch bench`` to compare with: the friction-cone QPs of one
SCOPE trial solved one particle at a time with cvxpy, as the SCOPE authors' code does.

``min_{alpha >= 0} 1/2 (w - B alpha)^T S^-1 (w - B alpha)``, a new cvxpy problem built for every
particle and solved with cvxpy's default solver. :func:`reference_problems` takes a sample of
the trial's own QPs (from a CPFGrasp run over the trial's pose hypotheses), :func:`solve_cvxpy`
times their solves, :func:`agreement` checks cvxpy's optima against ours (the tensorized
:func:`~scope_torch.cone.cone_nnls_from_frame`) on the same problems, and :func:`run_reference`
does all three and returns the record ``bench`` reports under ``"reference"``.

cvxpy is in the ``bench`` extra (``pip install 'scope_torch[bench]'``) and is imported only
when :func:`solve_cvxpy` runs.
"""

from __future__ import annotations

import math
import statistics
import time
from dataclasses import replace
from typing import Any

import torch

from .. import geometry as geo
from ..cone import cone_nnls_from_frame, contact_wrench_basis, friction_cone_edges
from ..cpf import CPFGrasp
from .args import CLIError

__all__ = ["reference_problems", "solve_cvxpy", "agreement", "run_reference"]


def reference_problems(
    event: Any, cfg: Any, T_hyp: dict[str, torch.Tensor], n: int, seed: int = 0
) -> list[dict[str, Any]]:
    """``n`` of the trial's own CPFGrasp QPs (half per object): a CPFGrasp run over the pose
    hypotheses ``T_hyp[k] (H, 4, 4)`` records every step's particles; a random sample of
    (step, hypothesis, particle) gives ``B = [R_c; [r]x R_c] E (6 x N_f)``, ``w``, ``S``, the
    point and frame, and CPFGrasp's own cost. All float64, CPU."""

    ccfg = replace(cfg.cpf_config(), record_history=True)
    cpf = CPFGrasp(ccfg)
    gen = torch.Generator().manual_seed(seed)
    E = friction_cone_edges(cfg.mu, cfg.n_f, dtype=torch.float64)
    out: list[dict[str, Any]] = []
    for j, k in enumerate(("poker", "tool")):
        m = getattr(event, k).to(dtype=torch.float64, device="cpu")
        T = T_hyp[k].detach().to(torch.float64).cpu()
        bel = cpf.run(m, T_ee_obj=T, generator=gen, check=False)
        hist = bel.history
        want = n // 2 + (n % 2 if j == 1 else 0)
        H, N = T.shape[0], ccfg.n_particles
        pick = torch.randperm(len(hist) * H * N, generator=gen)[:want]
        nrm = m.object.surface_normals.detach().to(torch.float64).cpu()
        S = m.wrench_cov.detach().to(torch.float64).cpu()
        w = m.wrench.detach().to(torch.float64).cpu()
        for f in pick.tolist():
            s, rem = divmod(f, H * N)
            h, i = divmod(rem, N)
            g = int(hist[s]["indices"][h, i])
            R_c = T[h, :3, :3] @ geo.rotation_from_z(nrm[g])
            r_e = hist[s]["points_ee"][h, i].to(torch.float64)
            B = contact_wrench_basis(R_c, r_e) @ E
            out.append(
                {
                    "object": k,
                    "B": B,
                    "w": w,
                    "S": S,
                    "R": R_c,
                    "p": r_e,
                    "E": E,
                    "cpf_cost": float(hist[s]["costs"][h, i]),
                }
            )
    return out


def solve_cvxpy(problems: list[dict[str, Any]], warmup: int = 5) -> dict[str, Any]:
    """Solve each problem as the authors' code does: a new cvxpy problem per particle,
    ``min 1/2 (w - B a)^T S^-1 (w - B a), a >= 0``, cvxpy's default solver. Returns the
    per-solve times (problem construction + solve) and the optima."""
    try:
        import cvxpy as cp
    except ImportError:
        raise CLIError(
            "the reference (the authors' per-particle cvxpy solves) needs cvxpy, which is not "
            "installed: pip install 'scope_torch[bench]' (or run bench with --no-reference)"
        ) from None
    import numpy as np

    def one(pr: dict[str, Any]) -> tuple[float, Any, str, str]:
        B = pr["B"].numpy()
        w = pr["w"].numpy()
        Sinv = np.linalg.inv(pr["S"].numpy())
        t0 = time.perf_counter()
        a = cp.Variable(B.shape[1])
        prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(w - B @ a, Sinv)), [a >= 0])
        prob.solve()
        dt = time.perf_counter() - t0
        solver = prob.solver_stats.solver_name if prob.solver_stats else "?"
        return dt, a.value, prob.status, solver

    for pr in problems[:warmup]:
        one(pr)
    times, alphas, status, solvers = [], [], [], set()
    for pr in problems:
        dt, a, st, sv = one(pr)
        times.append(dt)
        alphas.append(a)
        status.append(st)
        solvers.add(sv)
    return {
        "times": times,
        "alphas": alphas,
        "status": status,
        "solvers": sorted(solvers),
        "cvxpy_version": cp.__version__,
    }


def agreement(problems: list[dict[str, Any]], cvx: dict[str, Any]) -> dict[str, Any]:
    """Our cost (cone_nnls_from_frame, float64) against cvxpy's optimum, evaluated on the same
    objective ``(w - B a)^T S^-1 (w - B a)`` (a clipped at 0)."""

    R = torch.stack([p["R"] for p in problems])
    pp = torch.stack([p["p"] for p in problems])
    w = torch.stack([p["w"] for p in problems])
    W = torch.stack([1.0 / torch.diagonal(p["S"]) for p in problems])
    ours = cone_nnls_from_frame(R, pp, problems[0]["E"], w, W, weight_kind="diagonal").cost
    rel, ok = [], 0
    ours_lower = 0
    worse = 0
    for i, (pr, a) in enumerate(zip(problems, cvx["alphas"], strict=True)):
        if a is None:
            rel.append(float("nan"))
            continue
        at = torch.as_tensor(a, dtype=torch.float64).clamp(min=0)
        r = pr["w"] - pr["B"] @ at
        c_cvx = float(r @ torch.linalg.solve(pr["S"], r))
        c_ours = float(ours[i])
        scale = max(abs(c_ours), abs(c_cvx), 1e-12)
        d = (c_cvx - c_ours) / scale
        rel.append(d)
        ok += abs(d) <= 1e-3
        ours_lower += d > 1e-6
        worse += d < -1e-6
    finite = [abs(x) for x in rel if math.isfinite(x)]
    cpf = torch.tensor([p["cpf_cost"] for p in problems], dtype=torch.float64)
    return {
        "n": len(problems),
        "within_1e-3": int(ok),
        "median_abs_rel_diff": statistics.median(finite) if finite else float("nan"),
        "max_abs_rel_diff": max(finite) if finite else float("nan"),
        "ours_lower_by_more_than_1e-6": int(ours_lower),
        "cvxpy_lower_by_more_than_1e-6": int(worse),
        "cvxpy_not_optimal": sum(s != "optimal" for s in cvx["status"]),
        "max_rel_diff_vs_cpf_cost": float(((ours - cpf).abs() / cpf.abs().clamp(min=1e-12)).max()),
    }


# ------------------------------------------------------------------------------ SCOPE timing


def run_reference(
    event: Any, cfg: Any, T_hyp: dict[str, torch.Tensor], n: int, seed: int = 0
) -> dict[str, Any]:
    """The authors' way on ``n`` of the trial's QPs (:func:`reference_problems` of ``event``,
    ``cfg``, the pose hypotheses ``T_hyp``, CPU): the per-solve times (median, mean), the
    trial's count of solves ``N_os * N_opp * N_cs * 2 objects * N_clp`` and the agreement with
    our costs; the record ``bench`` keeps under ``"reference"``."""
    probs = reference_problems(event, cfg, T_hyp, n, seed)
    cvx = solve_cvxpy(probs)
    n_solves = cfg.n_os * cfg.n_opp * cfg.n_cs * 2 * cfg.n_clp
    mean = statistics.fmean(cvx["times"])
    return {
        "method": "cvxpy, one problem per particle rebuilt and solved in a Python loop: "
        "min_{a>=0} 1/2 (w - B a)^T S^-1 (w - B a), default solver",
        "solver": ",".join(cvx["solvers"]),
        "cvxpy_version": cvx["cvxpy_version"],
        "sampled_solves": len(probs),
        "median_solve_s": statistics.median(cvx["times"]),
        "mean_solve_s": mean,
        "solves_per_trial": n_solves,
        "solves_formula": "N_os * N_opp * N_cs * 2 objects * N_clp = "
        f"{cfg.n_os} * {cfg.n_opp} * {cfg.n_cs} * 2 * {cfg.n_clp}",
        "trial_s_from_mean": mean * n_solves,
        "not_counted": "their per-point SDF penetration loop and the rest of their "
        "Python loop: the reference time is a lower bound",
        "agreement": agreement(probs, cvx),
    }
