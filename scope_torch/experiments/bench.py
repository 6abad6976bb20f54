"""``scope-torch bench``: how fast scope_torch is, and how fast the authors' way is, in one run.

What is timed (median of repeated runs after a warm-up; SCOPE's eager ops on
``ScopeConfig.num_threads`` threads (1), the fused kernels of :mod:`scope_torch.fast` on
``--threads`` threads, default every core):

* **the fast path**: whether its kernels are available, how long their first build or cached
  load took (the first-call cost), and the first SCOPE call of the process against the
  steady state; one trial with the fast path switched off (the eager path) in the same run;
  one trial and batched trials at every kernel thread count from 1 to the core count.
* **NNLS problems per second**: the friction-cone fit ``cone_nnls_from_frame`` (eager,
  certified, differentiable), the fused kernel ``fast.cone_fit`` (what CPFGrasp's loop runs)
  and the general active-set ``nnls`` on the same problems (m = 6 rows, n = N_f = 8
  unknowns), float32 and float64, in one large batch; and the latency of one call at the size
  of one CPFGrasp step of one SCOPE trial (N_opp x N_clp problems).
* **one CPFGrasp step** of one object at SCOPE's shape (N_opp pose hypotheses x N_clp
  particles), and **one SCOPE trial** at the paper's parameters (``ScopeConfig()``).
* **batched trials per second**: ``Scope.run_batch`` over many simulated trials in one call,
  and the same trials in calls of ``--chunk`` trials; one trial in float32.
* **the authors' way**, in the same run: the same trial's friction-cone QPs (taken from a
  CPFGrasp run over the trial's pose hypotheses) solved one at a time with cvxpy, as their
  code does -- ``min_{alpha >= 0} 1/2 (w - B alpha)^T S^-1 (w - B alpha)``, the problem
  rebuilt for every particle, cvxpy's default solver. A sample of solves is timed and scaled
  by the trial's count of solves (``N_os * N_opp * N_cs * 2 objects * N_clp``); their
  per-point penetration loop is not counted, so the reference time is a lower bound. The
  cvxpy optima are checked against ours (cost) on the sampled problems.
* **several touches**, each as a time and as a multiple of the one trial timed in this run: a
  touch rig's build, SCOPE's update with memory after touch k (k = 1 .. 6, all touches hits),
  the info_gain selection over 24 candidates, one planning call (``st.plan_touches``, where the
  library has it) and the compute of a whole 6-touch episode (updates, selections, planning);
  with ``--touch-rigs N`` also the build and the episode batched over N rigs (per rig).
* **scaling**: trial time over N_opp and N_clp (two 1-D sweeps through the paper's point),
  split into CPFGrasp and pair-loss time, with log-log fitted exponents.

The authors' way is :mod:`scope_torch.experiments.cvxpy_reference`; cvxpy is in the ``bench``
extra (``pip install 'scope_torch[bench]'``) and is imported only for that part.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import torch

from .. import fast, sim
from .. import geometry as geo
from ..cone import FrictionCone, cone_nnls_from_frame, contact_wrench_basis, friction_cone_edges
from ..nnls import nnls
from ..progress import progress
from ..scope import Scope, ScopeConfig
from .args import nonnegative_int
from .common import (
    add_common,
    add_device,
    formatter,
    options,
    positive_int,
    resolve_device,
    set_threads,
    write_json,
)
from .common import log as _log
from .cvxpy_reference import run_reference

__all__ = [
    "add_parser",
    "format",
    "run",
    "run_bench",
    "format_bench",
    "cpu_model",
    "add_commands",
]

N_OPP_SWEEP = (5, 10, 20, 40)
N_CLP_SWEEP = (10, 20, 40, 80)


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), or what the platform module knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _planner() -> Callable[..., Any] | None:
    """``scope_torch.plan_touches`` where the library has it, else None."""
    import scope_torch

    return getattr(scope_torch, "plan_touches", None)


def _episode(
    scope: Scope, rigs: list[Any], n_touches: int, seed: int, candidates: int, plan: Any
) -> dict[str, Any]:
    """One episode on ``rigs`` (one trial, or a batch of them in each call): the standard first
    poke, then ``n_touches - 1`` times planning (``plan``, else each rig's fixed candidates),
    the info_gain selection, the touch and SCOPE's update with memory. The compute (updates,
    selections, planning calls) is timed per call; the simulated touches are not counted. A
    planning call that raises (``PlanningError``: some trial has no realisable poke) is timed
    and recorded in ``plan_fallbacks``, and that touch uses the fixed candidates."""
    from ..active import CandidateSet, select_touch
    from ..events import stack_events

    for rig in rigs:
        rig.restart()
    B = len(rigs)
    gen = torch.Generator().manual_seed(seed)
    result, upd, sel, pl, missed, fallbacks = None, [], [], [], [], []
    for k in range(n_touches):
        chosen: list[Any] = [None] * B
        if result is not None:
            t0 = time.perf_counter()
            cands = None
            if plan is not None:
                try:
                    cands = plan(result, k=candidates, seed=seed * 1000 + k)
                    cands = cands if isinstance(cands, list) else [cands]
                except RuntimeError as exc:  # PlanningError: a trial without a realisable poke
                    fallbacks.append(f"touch {k + 1}: {exc}")
                pl.append(time.perf_counter() - t0)
            planned = cands is not None
            if not planned:  # no planner, or it found nothing: the rigs' fixed candidates
                cands = [rig.candidates for rig in rigs]
            t0 = time.perf_counter()
            cs = cands[0] if B == 1 else CandidateSet.stack(cands)
            idx = select_touch(result, cs, seed=seed * 1000 + k)
            sel.append(time.perf_counter() - t0)
            idx = [int(idx)] if B == 1 else [int(i) for i in idx]
            chosen = [c[i] if planned else i for c, i in zip(cands, idx, strict=True)]
        evs = [rig.touch(c) for rig, c in zip(rigs, chosen, strict=True)]
        ev = evs[0] if B == 1 else stack_events(evs)
        t0 = time.perf_counter()
        result = scope.run(ev, init=result, generator=gen)
        upd.append(time.perf_counter() - t0)
        missed.append(float(torch.as_tensor(ev.miss, dtype=torch.float64).mean()))
    return {
        "update_s": upd,
        "select_s": sel,
        "plan_s": pl,
        "miss_rate": missed,
        "plan_fallbacks": fallbacks,
        "compute_s": sum(upd) + sum(sel) + sum(pl),
    }


def _bench_touches(
    cfg: ScopeConfig,
    seed: int,
    n_candidates: int,
    n_touches: int,
    single_s: float,
    rigs: int = 0,
    quiet: bool = True,
) -> dict[str, Any]:
    """Several touches, each cost as a time and as a multiple of one single-touch trial
    (``single_s``, timed in the same run):

    * ``rig_build``: one ``TouchRig`` (warm: a fresh seed in a process that built one);
    * ``update``: SCOPE's update with memory after touch k, on a sequence of touches that all
      hit (the rig's candidates that hit, in order), for every k up to ``n_touches``;
    * ``select``: the info_gain selection over the candidates (median over the episode);
    * ``plan``: one ``st.plan_touches`` call (``k = n_candidates``), where the library has it
      (else ``"unavailable"``);
    * ``episode``: the compute of one whole ``n_touches``-touch episode (updates, selections,
      planning calls; planned touches where planning exists, else the fixed candidates);
    * ``batch`` (``rigs`` > 0): the build and the episode batched over ``rigs`` rigs, per rig.
    """
    from ..sim.touch_rig import build_touch_rigs

    plan = _planner()
    sim.TouchRig(seed=seed + 7919, n_candidates=n_candidates)  # warm-up: models and contexts
    t0 = time.perf_counter()
    rig = sim.TouchRig(seed=seed, n_candidates=n_candidates)
    build_s = time.perf_counter() - t0
    scope = Scope(cfg)
    gen = torch.Generator().manual_seed(seed)
    first = scope.run(rig.touch(None), generator=gen)  # warm-up: this rig's tables
    from ..active import select_touch

    select_touch(first, rig.candidates, seed=seed)
    if plan is not None:
        plan(first, k=n_candidates, seed=seed)  # warm-up
    # the update at k touches, all hits
    rig.restart()
    hits = [e for e in (rig.touch(i) for i in range(len(rig.candidates))) if not e.miss]
    hits = hits[:n_touches]
    update_s: dict[int, float] = {}
    result = None
    for k, ev in enumerate(hits, 1):
        t0 = time.perf_counter()
        result = scope.run(ev, init=result, generator=gen)
        update_s[k] = time.perf_counter() - t0
    plan_s = None
    if plan is not None and result is not None:
        t0 = time.perf_counter()
        plan(result, k=n_candidates, seed=seed)
        plan_s = time.perf_counter() - t0
    ep = _episode(scope, [rig], n_touches, seed, n_candidates, plan)
    select_s = statistics.median(ep["select_s"]) if ep["select_s"] else None

    def x(v: float | None) -> float | None:
        return None if v is None else v / single_s

    out: dict[str, Any] = {
        "candidates": n_candidates,
        "touches": n_touches,
        "search": None if cfg.search is None else asdict(cfg.search),
        "single_trial_s": single_s,
        "rig_build": {"s": build_s, "x_trial": x(build_s)},
        "update": {
            "k": list(update_s),
            "s": list(update_s.values()),
            "x_trial": [x(v) for v in update_s.values()],
            "hits": len(hits),
        },
        "select": {"s": select_s, "x_trial": x(select_s)},
        "plan": (
            {"s": plan_s, "x_trial": x(plan_s), "k": n_candidates}
            if plan_s is not None
            else "unavailable"
        ),
        "episode": {
            "s": ep["compute_s"],
            "x_trial": x(ep["compute_s"]),
            "planned": plan is not None,
            "update_s": ep["update_s"],
            "select_s": ep["select_s"],
            "plan_s": ep["plan_s"],
            "miss_rate": ep["miss_rate"],
            "plan_fallbacks": ep["plan_fallbacks"],
        },
    }
    if rigs:
        _log(quiet, f"bench: the episode batched over {rigs} rigs")
        t0 = time.perf_counter()
        many = build_touch_rigs(
            range(seed + 1, seed + 1 + rigs),
            n_candidates=n_candidates,
            quiet=quiet,
            desc="bench: building touch rigs",
        )
        bs = (time.perf_counter() - t0) / rigs
        epb = _episode(scope, many, n_touches, seed, n_candidates, plan)
        per = epb["compute_s"] / rigs
        out["batch"] = {
            "rigs": rigs,
            "rig_build": {"s_per_rig": bs, "x_trial": x(bs)},
            "episode": {
                "s_per_rig": per,
                "x_trial": x(per),
                "update_s_per_rig": [u / rigs for u in epb["update_s"]],
                "select_s_per_rig": [u / rigs for u in epb["select_s"]],
                "plan_s_per_rig": [u / rigs for u in epb["plan_s"]],
                "miss_rate": epb["miss_rate"],
                "plan_fallbacks": epb["plan_fallbacks"],
            },
        }
    return out


def _timed(fn: Callable[[], Any], repeats: int, warmup: int, device: torch.device):
    """``(median seconds, all times, last return value)`` of ``fn`` after ``warmup`` calls."""
    out = None
    for _ in range(warmup):
        out = fn()
    _sync(device)
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times, out


# ------------------------------------------------------------------------------ problems
def _random_problems(event: Any, n: int, n_f: int, mu: float, dtype, device, seed: int = 0):
    """``n`` friction-cone problems like CPFGrasp's: surface points and normals of the tool
    under in-hand poses from the prior box, the tool arm's measured wrench and Sigma_m."""

    gen = torch.Generator().manual_seed(seed)
    obj = event.tool.object
    pts = obj.surface_points.detach().to(torch.float64).cpu()
    nrm = obj.surface_normals.detach().to(torch.float64).cpu()
    idx = torch.randint(pts.shape[0], (n,), generator=gen)
    half = torch.tensor([0.03, 0.03, math.radians(45.0)], dtype=torch.float64)
    xzt = (2 * torch.rand(n, 3, generator=gen, dtype=torch.float64) - 1) * half
    T = geo.se2_to_matrix(xzt) @ obj.T_ee_obj_nominal.to(torch.float64).cpu()
    R = T[:, :3, :3] @ geo.rotation_from_z(nrm[idx])
    p = (T[:, :3, :3] @ pts[idx][..., None])[..., 0] + T[:, :3, 3]
    w = event.tool.wrench.detach().to(torch.float64).cpu().expand(n, 6)
    weight = 1.0 / torch.diagonal(event.tool.wrench_cov.detach().to(torch.float64).cpu())
    weight = weight.expand(n, 6)
    E = friction_cone_edges(mu, n_f, dtype=torch.float64)
    kw = dict(dtype=dtype, device=device)
    return (
        R.to(**kw).contiguous(),
        p.to(**kw).contiguous(),
        E.to(**kw),
        w.to(**kw).contiguous(),
        weight.to(**kw).contiguous(),
    )


def _bench_nnls(event: Any, cfg: Any, n: int, repeats: int, device: torch.device):

    rates: dict[str, dict[str, float]] = {"cone_nnls_from_frame": {}, "nnls": {}}
    small: dict[str, float] = {}
    n_small = cfg.n_opp * cfg.n_clp
    n_gen = max(1, n // 4)  # the general active-set solver is slower: a smaller batch
    for dt in (torch.float32, torch.float64):
        name = str(dt).replace("torch.", "")
        R, p, E, w, W = _random_problems(event, n, cfg.n_f, cfg.mu, dt, device)
        t, _, _ = _timed(
            lambda R=R, p=p, E=E, w=w, W=W: cone_nnls_from_frame(
                R, p, E, w, W, weight_kind="diagonal", check=False
            ),
            repeats,
            1,
            device,
        )
        rates["cone_nnls_from_frame"][name] = n / t
        if fast.enabled() and device.type == "cpu":
            cone = FrictionCone(edges=E)
            t, _, _ = _timed(
                lambda R=R, p=p, w=w, W=W, cone=cone: fast.cone_fit(R, p, cone, w, W, check=False),
                repeats,
                1,
                device,
            )
            rates.setdefault("fast.cone_fit", {})[name] = n / t
        A = contact_wrench_basis(R[:n_gen], p[:n_gen]) @ E
        t, _, _ = _timed(
            lambda A=A, w=w, W=W: nnls(
                A, w[:n_gen], W[:n_gen], weight_kind="diagonal", check=False
            ),
            repeats,
            1,
            device,
        )
        rates["nnls"][name] = n_gen / t
        t, _, _ = _timed(
            lambda R=R, p=p, E=E, w=w, W=W: cone_nnls_from_frame(
                R[:n_small],
                p[:n_small],
                E,
                w[:n_small],
                W[:n_small],
                weight_kind="diagonal",
                check=False,
            ),
            max(5, repeats * 5),
            3,
            device,
        )
        small[name] = t
    sizes = {"cone_nnls_from_frame": n, "nnls": n_gen, "small": n_small}
    if "fast.cone_fit" in rates:
        sizes["fast.cone_fit"] = n
    return rates, small, sizes


class _PartTimer:
    """Times ``scope.cpf.run_many`` and ``scope._pair_losses`` of one Scope instance (instance
    attributes shadow the methods; the class and other instances are untouched)."""

    def __init__(self, scope: Any, device: torch.device) -> None:
        self.t = {"cpf_s": 0.0, "pair_s": 0.0}
        cpf_run, pair = scope.cpf.run_many, scope._pair_losses

        def timed(fn: Callable, key: str) -> Callable:
            def wrapper(*a: Any, **kw: Any) -> Any:
                t0 = time.perf_counter()
                out = fn(*a, **kw)
                _sync(device)
                self.t[key] += time.perf_counter() - t0
                return out

            return wrapper

        scope.cpf.run_many = timed(cpf_run, "cpf_s")
        scope._pair_losses = timed(pair, "pair_s")

    def reset(self) -> None:
        self.t = {"cpf_s": 0.0, "pair_s": 0.0}


def _fit_exponent(ns: list[int], ts: list[float]) -> float:
    """Least-squares slope of log t against log n."""
    if len(ns) < 2:
        return float("nan")
    x = [math.log(v) for v in ns]
    y = [math.log(max(v, 1e-12)) for v in ts]
    mx, my = sum(x) / len(x), sum(y) / len(y)
    sxx = sum((a - mx) ** 2 for a in x)
    return sum((a - mx) * (b - my) for a, b in zip(x, y, strict=True)) / sxx


def _scaling(
    event: Any,
    base: Any,
    sweeps: dict[str, tuple[int, ...]],
    repeats: int,
    seed: int,
    device: torch.device,
    quiet: bool,
) -> dict[str, Any]:

    out: dict[str, Any] = {}
    jobs = [(key, v) for key, vals in sweeps.items() for v in vals]
    res: dict[tuple[str, int], tuple[float, dict[str, float]]] = {}
    for key, v in progress(jobs, desc="bench: scaling", quiet=quiet):
        cfg = replace(base, **{key: v})
        s = Scope(cfg)
        timer = _PartTimer(s, device)
        times, parts = [], []
        s.run(event, seed=seed)  # warm-up
        for _ in range(max(1, repeats)):
            timer.reset()
            t0 = time.perf_counter()
            s.run(event, seed=seed)
            _sync(device)
            times.append(time.perf_counter() - t0)
            parts.append(dict(timer.t))
        t_med = statistics.median_low(times)  # an actual run, so its parts add up
        res[(key, v)] = (t_med, parts[times.index(t_med)])
    for key, vals in sweeps.items():
        other = "n_clp" if key == "n_opp" else "n_opp"
        sw = {
            "values": list(vals),
            "fixed": {other: getattr(base, other), "n_os": base.n_os, "n_cs": base.n_cs},
            "total_s": [res[(key, v)][0] for v in vals],
            "cpf_s": [res[(key, v)][1]["cpf_s"] for v in vals],
            "pair_s": [res[(key, v)][1]["pair_s"] for v in vals],
        }
        sw["other_s"] = [
            max(0.0, a - b - c)
            for a, b, c in zip(sw["total_s"], sw["cpf_s"], sw["pair_s"], strict=True)
        ]
        sw["exponent"] = {
            p: _fit_exponent(sw["values"], sw[p]) for p in ("total_s", "cpf_s", "pair_s")
        }
        # exponent over the upper half of the sweep (closer to the asymptotic regime)
        hi = len(vals) // 2
        sw["exponent_upper"] = (
            {
                p: _fit_exponent(sw["values"][hi - 1 :], sw[p][hi - 1 :])
                for p in ("total_s", "cpf_s", "pair_s")
            }
            if hi >= 1
            else {}
        )
        out[key] = sw
    return out


# ------------------------------------------------------------------------------ main
def run_bench(
    threads: int | None = None,
    device: str = "cpu",
    quick: bool = False,
    trials: int | None = None,
    solves: int | None = None,
    n_os: int | None = None,
    n_cs: int | None = None,
    repeats: int | None = None,
    nnls_batch: int | None = None,
    chunk: int | None = 10,
    reference: bool = True,
    scaling: bool = True,
    plot_dir: str | Path | None = None,
    seed: int = 0,
    quiet: bool = True,
    touches: bool = True,
    touch_rigs: int = 0,
) -> dict[str, Any]:
    """Run the benchmark; returns the JSON-ready result (see the module docstring).

    ``touches``: also time several touches (``info["touches"]``, :func:`_bench_touches`: a rig
    build, the update at k touches that hit, the selection, a planning call, a whole episode;
    each as a time and a multiple of one trial); ``touch_rigs`` > 0: also the build and the
    episode batched over that many rigs.

    ``quick``: small sizes (10 batched trials, 50 cvxpy solves, 3-point scaling sweeps at
    N_os 2, one repeat; several touches: 3 touches, 8 candidates, a 2-iteration pose search
    and 3 chains of 5 steps) for a smoke test; the numbers are then rougher. ``n_os``/``n_cs``
    override the paper's parameters for every SCOPE timing (the reference count follows).
    """

    if isinstance(touch_rigs, bool) or not isinstance(touch_rigs, int) or touch_rigs < 0:
        raise ValueError(f"touch_rigs must be an integer >= 0, got {touch_rigs!r}")
    saved_kernel_threads = fast._threads[0]
    if threads is not None:
        fast.set_kernel_threads(int(threads))
    try:
        return _run_bench(**{k: v for k, v in locals().items() if k != "saved_kernel_threads"})
    finally:  # --threads sets the kernels' count for this run only
        fast.set_kernel_threads(saved_kernel_threads)


def _run_bench(
    threads: int | None,
    device: str,
    quick: bool,
    trials: int | None,
    solves: int | None,
    n_os: int | None,
    n_cs: int | None,
    repeats: int | None,
    nnls_batch: int | None,
    chunk: int | None,
    reference: bool,
    scaling: bool,
    plot_dir: str | Path | None,
    seed: int,
    quiet: bool,
    touches: bool,
    touch_rigs: int,
) -> dict[str, Any]:
    dev = resolve_device(device)
    n_threads = set_threads(threads)
    t_fast = time.perf_counter()
    fast_info = fast.build_info()  # builds or loads the kernels: the fast path's first call
    fast_info["first_call_s"] = time.perf_counter() - t_fast
    fast_info["kernel_threads"] = fast.kernel_threads()
    trials = trials or (10 if quick else 100)
    solves = solves or (50 if quick else 200)
    repeats = repeats or (1 if quick else 3)
    nnls_batch = nnls_batch or (20_000 if quick else 200_000)
    over = {k: v for k, v in dict(n_os=n_os, n_cs=n_cs).items() if v is not None}
    cfg = ScopeConfig(**over)
    t_start = time.perf_counter()
    info: dict[str, Any] = {
        "threads": n_threads,
        "torch_version": torch.__version__,
        "cpu_model": cpu_model(),
        "device": str(dev),
        "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else cpu_model(),
        "python": platform.python_version(),
        "quick": bool(quick),
        "repeats": repeats,
        "fast": fast_info,
        "eager_threads": cfg.num_threads,
        "config": {
            k: (list(v) if isinstance(v, tuple) else v)
            for k, v in asdict(cfg).items()
            if k not in ("refine", "init_box")
        },
        "paper_parameters": not over,
        "seed": int(seed),
        "options": options(
            quick=bool(quick),
            trials=trials,
            solves=solves,
            repeats=repeats,
            nnls_batch=nnls_batch,
            chunk=chunk,
            reference=bool(reference),
            scaling=bool(scaling),
            touches=bool(touches),
            touch_rigs=int(touch_rigs),
            n_os=n_os,
            n_cs=n_cs,
            plot_dir=plot_dir,
        ),
    }
    _log(
        quiet,
        f"bench: {n_threads} thread(s), torch {torch.__version__}, {info['cpu_model']}, "
        f"device {dev}",
    )
    t0 = time.perf_counter()
    events = sim.sample_dual_arm_events(trials, seed=seed)
    _log(quiet, f"bench: sampled {trials} events in {time.perf_counter() - t0:.1f} s")
    if dev.type != "cpu":
        events = events.to(device=dev)
    event = events[0]
    blockers: list[str] = []

    # NNLS
    _log(quiet, f"bench: NNLS, {nnls_batch} problems per batch")
    rates, small, sizes = _bench_nnls(event, cfg, nnls_batch, max(3, repeats), dev)
    info["nnls_per_s"] = rates
    info["nnls_batch"] = sizes
    info["nnls_call_s"] = {"problems": sizes["small"], **small}

    # one SCOPE trial, one CPFGrasp step
    scope = Scope(cfg)
    _log(quiet, "bench: one SCOPE trial")
    try:
        t_first = time.perf_counter()
        scope.run(event, seed=seed)  # the process's first call: tables, SDF grids, clusters
        _sync(dev)
        info["scope_first_call_s"] = time.perf_counter() - t_first
        t, times, result = _timed(lambda: scope.run(event, seed=seed), repeats, 1, dev)
    except (RuntimeError, ValueError) as e:
        if dev.type == "cpu":
            raise
        blockers.append(f"Scope.run on {dev}: {type(e).__name__}: {e}")
        info["device_blockers"] = blockers
        info["scope_trial_s"] = info["reference_trial_s"] = info["speedup"] = None
        info["batched_trials_per_s"] = None
        info["elapsed_s"] = time.perf_counter() - t_start
        return info
    info["scope_trial_s"] = t
    info["scope_trial_times_s"] = times
    if fast.enabled() and dev.type == "cpu":
        with fast.use_fast(False):
            t_e, times_e, res_e = _timed(lambda: scope.run(event, seed=seed), repeats, 1, dev)
        info["scope_trial_eager_s"] = t_e
        info["scope_trial_eager_times_s"] = times_e
        info["fast_speedup"] = t_e / t
        info["fast_same_particles"] = all(
            torch.equal(result.particles[k], res_e.particles[k]) for k in ("poker", "tool")
        )
    ev32 = event.to(dtype=torch.float32)
    t32, _, _ = _timed(lambda: scope.run(ev32, seed=seed), repeats, 1, dev)
    info["scope_trial_float32_s"] = t32
    T_hyp = {k: result.poses[k].T_ee_obj for k in ("poker", "tool")}
    cpf = scope.cpf
    timer_1 = _PartTimer(scope, dev)
    scope.run(event, seed=seed)
    info["scope_trial_parts_s"] = dict(timer_1.t)
    t_cpf, _, _ = _timed(
        lambda: cpf.run(
            event.tool,
            T_ee_obj=T_hyp["tool"],
            generator=torch.Generator().manual_seed(seed),
            check=False,
        ),
        max(3, repeats),
        1,
        dev,
    )
    info["cpfgrasp_run_s"] = t_cpf
    info["cpfgrasp_step_s"] = t_cpf / cfg.n_cs
    info["cpfgrasp_step_shape"] = {"hypotheses": cfg.n_opp, "particles": cfg.n_clp}

    # batched trials
    _log(quiet, f"bench: {trials} trials batched")
    scope_b = Scope(cfg)
    scope_b.run_batch(events[: min(2, trials)], seed=seed)  # warm-up at a small batch
    timer_b = _PartTimer(scope_b, dev)
    t_b, times_b, _ = _timed(
        lambda: scope_b.run_batch(events, seed=seed), 1 if trials >= 50 else repeats, 0, dev
    )
    info["batched_trials"] = trials
    info["batched_s"] = t_b
    info["batched_trials_per_s"] = trials / t_b
    n_runs = 1 if trials >= 50 else repeats
    info["batched_parts_per_trial_s"] = {k: v / (n_runs * trials) for k, v in timer_b.t.items()}
    timer_b.reset()
    if chunk and chunk < trials:
        # the same trials in run_batch calls of `chunk` trials (smaller tensors, cache-friendly)
        _log(quiet, f"bench: {trials} trials in run_batch calls of {chunk}")

        def chunked() -> None:
            for s0 in range(0, trials, chunk):
                scope_b.run_batch(events[s0 : s0 + chunk], seed=seed)

        t_c, _, _ = _timed(chunked, 1 if trials >= 50 else repeats, 0, dev)
        info["chunked"] = {"chunk": chunk, "s": t_c, "trials_per_s": trials / t_c}

    if fast.enabled() and dev.type == "cpu":
        info["kernel_thread_sweep"] = _thread_sweep(cfg, events, seed, repeats, quiet)

    if touches and dev.type == "cpu":
        _log(quiet, "bench: several touches on a touch rig")
        tcfg = cfg
        if quick and cfg.search is not None:  # a smoke test: a short search and chains
            tcfg = replace(cfg, search=replace(cfg.search, iterations=2, chains=3, chain_steps=5))
        info["touches"] = _bench_touches(
            tcfg,
            seed,
            8 if quick else 24,
            3 if quick else 6,
            t,
            rigs=touch_rigs,
            quiet=quiet,
        )

    # the authors' way
    n_solves = cfg.n_os * cfg.n_opp * cfg.n_cs * 2 * cfg.n_clp
    info["reference_solves_per_trial"] = n_solves
    if reference:
        _log(quiet, f"bench: cvxpy reference, {solves} sampled solves")
        ref = info["reference"] = run_reference(
            event.to(device="cpu") if dev.type != "cpu" else event,
            cfg,
            {k: v.cpu() for k, v in T_hyp.items()},
            solves,
            seed,
        )
        info["reference_trial_s"] = ref["median_solve_s"] * n_solves
        info["speedup"] = info["reference_trial_s"] / info["scope_trial_s"]
        info["speedup_batched"] = info["reference_trial_s"] * info["batched_trials_per_s"]
        info["speedup_float32"] = info["reference_trial_s"] / info["scope_trial_float32_s"]
        if "chunked" in info:
            info["speedup_chunked"] = info["reference_trial_s"] * info["chunked"]["trials_per_s"]
        info["speedup_best"] = max(
            info[k]
            for k in ("speedup", "speedup_batched", "speedup_float32", "speedup_chunked")
            if k in info
        )
    else:
        info["reference_trial_s"] = info["speedup"] = info["speedup_batched"] = None

    # scaling
    if scaling:
        sweeps = {
            "n_opp": N_OPP_SWEEP[:3] if quick else N_OPP_SWEEP,
            "n_clp": N_CLP_SWEEP[:3] if quick else N_CLP_SWEEP,
        }
        base = replace(cfg, n_os=min(cfg.n_os, 2)) if quick else cfg
        sc = _scaling(event, base, sweeps, 1 if quick else repeats, seed, dev, quiet)
        sc["threads"] = n_threads
        sc["expected"] = {
            "pair_losses": "L_C, L_F: N_opp^2 * N_clp^2 per iteration (every particle of every "
            "pose pair); L_P: N_opp^2 * (poker surface points)",
            "cpfgrasp": "N_opp * N_clp * N_cs per iteration (plus a per-call cost that does not "
            "grow with the batch)",
        }
        sc["dominant_at_paper_point"] = _dominant(sc, cfg)
        info["scaling"] = sc
        if plot_dir is not None:
            from ..viz import plot_scaling

            Path(plot_dir).mkdir(parents=True, exist_ok=True)
            info["scaling_figure"] = str(plot_scaling(sc, Path(plot_dir) / "bench_scaling.png"))
    if blockers:
        info["device_blockers"] = blockers
    info["elapsed_s"] = time.perf_counter() - t_start
    return info


def _thread_sweep(cfg: Any, events: Any, seed: int, repeats: int, quiet: bool) -> dict:
    """One trial and a batch of (up to) 20 trials at every kernel thread count from 1 to the
    cores this process may use; the kernel thread setting is restored afterwards."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    saved = fast._threads[0]
    default = fast.kernel_threads()
    scope = Scope(cfg)
    cpu = torch.device("cpu")
    batch = events[: min(20, events.batch_shape[0])]
    nb = batch.batch_shape[0]
    out: dict[str, Any] = {"threads": [], "trial_s": [], "batch_trials_per_s": [], "batch": nb}
    try:
        for n in range(1, cores + 1):
            fast.set_kernel_threads(n)
            _log(quiet, f"bench: kernel threads {n}")
            t1, _, _ = _timed(lambda: scope.run(events[0], seed=seed), repeats, 1, cpu)
            tb, _, _ = _timed(lambda: scope.run_batch(batch, seed=seed), 1, 1, cpu)
            out["threads"].append(n)
            out["trial_s"].append(t1)
            out["batch_trials_per_s"].append(nb / tb)
    finally:
        fast.set_kernel_threads(saved)
    out["default"] = default
    i_best = max(range(len(out["threads"])), key=lambda i: out["batch_trials_per_s"][i])
    out["fastest_batched"] = out["threads"][i_best]
    return out


def _dominant(sc: dict[str, Any], cfg: Any) -> dict[str, Any]:
    sw = sc.get("n_opp")
    if not sw or cfg.n_opp not in sw["values"]:
        return {}
    i = sw["values"].index(cfg.n_opp)
    tot = sw["total_s"][i]
    fr = {p: sw[p][i] / tot for p in ("cpf_s", "pair_s", "other_s")}
    return {"fractions": fr, "part": max(fr, key=fr.get).replace("_s", "")}


def format_bench(r: dict[str, Any]) -> str:
    """The benchmark as text (what ``scope-torch bench`` prints)."""
    c = r["config"]
    fi = r.get("fast") or {}
    L = [
        f"scope_torch bench: {r['threads']} thread(s), torch {r['torch_version']}, "
        f"{r['cpu_model']}, device {r['device']}" + (" (quick)" if r["quick"] else ""),
        (
            f"fast path: kernels on {fi.get('kernel_threads')} thread(s), eager ops on "
            f"{r.get('eager_threads')}; first call "
            + ("(a load of the cached build) " if fi.get("cached") else "(a compile) ")
            + f"{fi.get('first_call_s', float('nan')):.2f} s"
            if fi.get("available")
            else f"fast path unavailable (eager path): {fi.get('error')}"
        ),
        f"config: N_clp {c['n_clp']}, N_opp {c['n_opp']}, N_cs {c['n_cs']}, N_os {c['n_os']}, "
        f"N_f {c['n_f']}"
        + (" (the paper's SCOPE table)" if r["paper_parameters"] else " (overridden)"),
        "",
        "NNLS problems per second (m = 6, n = N_f = 8; one batch of "
        f"{r['nnls_batch']['cone_nnls_from_frame']} / {r['nnls_batch']['nnls']}):",
    ]
    for k, v in r["nnls_per_s"].items():
        L.append(f"  {k:22s} " + "  ".join(f"{d} {x:12,.0f}/s" for d, x in v.items()))
    s = r["nnls_call_s"]
    L.append(
        f"  one call of {s['problems']} problems (one CPFGrasp step of one trial): "
        + ", ".join(f"{d} {1e3 * s[d]:.3f} ms" for d in ("float32", "float64"))
    )
    if r.get("scope_trial_s") is None:
        L.append("SCOPE did not run on this device: " + "; ".join(r.get("device_blockers", [])))
        return "\n".join(L)
    L += [
        "",
        f"one CPFGrasp step ({r['cpfgrasp_step_shape']['hypotheses']} hypotheses x "
        f"{r['cpfgrasp_step_shape']['particles']} particles): {1e3 * r['cpfgrasp_step_s']:.2f} ms",
        f"one SCOPE trial:              {r['scope_trial_s']:.3f} s (median of "
        f"{len(r['scope_trial_times_s'])} after a warm-up; range "
        f"{min(r['scope_trial_times_s']):.3f}-{max(r['scope_trial_times_s']):.3f} s; first call "
        f"of the process {r.get('scope_first_call_s', float('nan')):.3f} s)",
        *(
            [
                f"  eager path (fast path off): {r['scope_trial_eager_s']:.3f} s -> fast path "
                f"{r['fast_speedup']:.1f}x, same particles: {r['fast_same_particles']}"
            ]
            if "scope_trial_eager_s" in r
            else []
        ),
        f"{r['batched_trials']} trials batched (run_batch): {r['batched_s']:.1f} s = "
        f"{r['batched_trials_per_s']:.2f} trials/s ({r['batched_s'] / r['batched_trials']:.3f} "
        "s per trial)",
    ]
    if "batched_parts_per_trial_s" in r and "scope_trial_parts_s" in r:
        a, b = r["scope_trial_parts_s"], r["batched_parts_per_trial_s"]
        L.append(
            f"  per trial, CPFGrasp / pair losses: one trial {a['cpf_s']:.3f} / "
            f"{a['pair_s']:.3f} s,"
            f" batched {b['cpf_s']:.3f} / {b['pair_s']:.3f} s"
        )
    if "chunked" in r:
        ch = r["chunked"]
        L.append(
            f"the same {r['batched_trials']} trials in calls of {ch['chunk']}: {ch['s']:.1f} s = "
            f"{ch['trials_per_s']:.2f} trials/s ({ch['s'] / r['batched_trials']:.3f} s per trial)"
        )
    if "scope_trial_float32_s" in r:
        L.append(f"one SCOPE trial in float32:   {r['scope_trial_float32_s']:.3f} s")
    if r.get("touches"):
        tc = r["touches"]

        def tx(d: dict[str, Any]) -> str:
            return f"{d['s']:.3f} s ({d['x_trial']:.1f} x a trial)"

        u = tc["update"]
        L.append(
            f"several touches (one rig, {tc['candidates']} candidates; x a trial of "
            f"{tc['single_trial_s']:.3f} s in this run):"
        )
        L.append(f"  rig build: {tx(tc['rig_build'])}")
        L.append(
            f"  update at k touches (all hits, {u['hits']} found): "
            + ", ".join(
                f"k={k}: {s_:.3f} s ({q:.1f} x)"
                for k, s_, q in zip(u["k"], u["s"], u["x_trial"], strict=True)
            )
        )
        if tc["select"]["s"] is not None:
            L.append(f"  selection (info_gain): {tx(tc['select'])}")
        pl = tc["plan"]
        L.append(
            f"  planning call (plan_touches, k={pl['k']}): {tx(pl)}"
            if isinstance(pl, dict)
            else "  planning call: unavailable (no scope_torch.plan_touches)"
        )
        ep = tc["episode"]
        L.append(
            f"  whole {tc['touches']}-touch episode's compute "
            f"({'planned' if ep['planned'] else 'fixed candidates'}): {tx(ep)}"
            + (
                f"; {len(ep['plan_fallbacks'])} planning call(s) found no poke (fixed used)"
                if ep.get("plan_fallbacks")
                else ""
            )
        )
        if "batch" in tc:
            bt = tc["batch"]
            L.append(
                f"  batched over {bt['rigs']} rigs, per rig: build "
                f"{bt['rig_build']['s_per_rig']:.3f} s ({bt['rig_build']['x_trial']:.1f} x), "
                f"episode {bt['episode']['s_per_rig']:.3f} s ({bt['episode']['x_trial']:.1f} x)"
            )
    sw = r.get("kernel_thread_sweep")
    if sw:
        L.append(
            "kernel threads: "
            + ", ".join(
                f"{n}: trial {t:.3f} s, {q:.1f} trials/s batched ({sw['batch']})"
                for n, t, q in zip(
                    sw["threads"], sw["trial_s"], sw["batch_trials_per_s"], strict=True
                )
            )
            + f"; default {sw['default']}, fastest batched {sw['fastest_batched']}"
        )
    ref = r.get("reference")
    if ref:
        a = ref["agreement"]
        L += [
            "",
            f"the authors' way (cvxpy {ref['cvxpy_version']}, solver {ref['solver']}, problem "
            "rebuilt per particle):",
            f"  {ref['sampled_solves']} of this trial's QPs timed: median "
            f"{1e3 * ref['median_solve_s']:.2f} ms, mean {1e3 * ref['mean_solve_s']:.2f} ms "
            "per solve",
            f"  scaled by {ref['solves_per_trial']:,} solves per trial ({ref['solves_formula']}):",
            f"  reference trial {r['reference_trial_s']:.1f} s (from the mean: "
            f"{ref['trial_s_from_mean']:.1f} s; their penetration loop not counted)",
            f"  speed-up, one trial:       {r['speedup']:8.0f}x",
            f"  speed-up, batched trials:  {r['speedup_batched']:8.0f}x",
            *(
                [f"  speed-up, chunks of {r['chunked']['chunk']}:     {r['speedup_chunked']:8.0f}x"]
                if "speedup_chunked" in r
                else []
            ),
            f"  speed-up, float32 trial:   {r['speedup_float32']:8.0f}x",
            f"  best: {r['speedup_best']:.0f}x (against the reference trial above)",
            f"  cvxpy vs ours (cost) on the sampled problems: {a['within_1e-3']}/{a['n']} within "
            f"1e-3 relative, median |rel diff| {a['median_abs_rel_diff']:.1e}, max "
            f"{a['max_abs_rel_diff']:.1e}; ours lower on {a['ours_lower_by_more_than_1e-6']}, "
            f"cvxpy lower on {a['cvxpy_lower_by_more_than_1e-6']}; cvxpy not 'optimal' on "
            f"{a['cvxpy_not_optimal']}",
        ]
    sc = r.get("scaling")
    if sc:
        L += ["", "scaling: seconds per trial (CPFGrasp / pair losses)"]
        for key in ("n_opp", "n_clp"):
            sw = sc[key]
            fixed = ", ".join(f"{a} {b}" for a, b in sw["fixed"].items())
            L.append(f"  {key.replace('n_', 'N_')} ({fixed}):")
            for v, t, cp_, pp in zip(
                sw["values"], sw["total_s"], sw["cpf_s"], sw["pair_s"], strict=True
            ):
                L.append(f"    {v:4d}  {t:8.3f} s   ({cp_:.3f} / {pp:.3f})")
            e = sw["exponent"]
            L.append(
                f"    fitted exponent: trial {e['total_s']:.2f}, CPFGrasp {e['cpf_s']:.2f}, "
                f"pair losses {e['pair_s']:.2f}  (expected: pair cost 2, CPFGrasp 1)"
            )
        d = sc.get("dominant_at_paper_point")
        if d:
            fr = d["fractions"]
            L.append(
                f"  at N_opp {c['n_opp']}, N_clp {c['n_clp']}: CPFGrasp "
                f"{100 * fr['cpf_s']:.0f}%, pair losses {100 * fr['pair_s']:.0f}%, rest "
                f"{100 * fr['other_s']:.0f}% of the trial -> {d['part']} dominates"
            )
        if "scaling_figure" in r:
            L.append(f"  figure: {r['scaling_figure']}")
    L.append(f"\nbench took {r['elapsed_s']:.0f} s")
    return "\n".join(L)


def _cmd_bench(args: argparse.Namespace) -> int:
    res = run_bench(
        threads=args.threads,
        device=args.device,
        quick=args.quick,
        trials=args.trials,
        solves=args.solves,
        n_os=args.n_os,
        n_cs=args.n_cs,
        repeats=args.repeats,
        chunk=args.chunk,
        reference=not args.no_reference,
        scaling=not args.no_scaling,
        touches=not args.no_touches,
        touch_rigs=args.touch_rigs,
        plot_dir=args.plot,
        seed=args.seed,
        quiet=args.quiet,
    )
    print(format_bench(res))
    write_json(args.json, res)
    return 0


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``bench`` on an argparse ``subparsers``; returns its parser."""
    s = subparsers.add_parser(
        "bench",
        help="speed: NNLS, CPFGrasp, SCOPE trials, the authors' cvxpy way, scaling",
        description=__doc__,
        formatter_class=formatter(),
    )
    add_common(s, trials_default=None)
    add_device(s)
    s.add_argument("--quick", action="store_true", help="small sizes, one repeat (smoke test)")
    s.add_argument(
        "--trials", type=positive_int, default=None, help="batched trials (default 100; quick 10)"
    )
    s.add_argument(
        "--solves",
        type=positive_int,
        default=None,
        help="cvxpy solves to time (default 200; quick 50)",
    )
    s.add_argument(
        "--repeats", type=positive_int, default=None, help="timed repeats (default 3; quick 1)"
    )
    s.add_argument(
        "--chunk",
        type=int,
        default=10,
        help="also time the trials in run_batch calls of this many (0: off)",
    )
    s.add_argument(
        "--n-os", type=positive_int, default=None, help="override N_os for every SCOPE timing"
    )
    s.add_argument(
        "--n-cs", type=positive_int, default=None, help="override N_cs for every SCOPE timing"
    )
    s.add_argument("--no-reference", action="store_true", help="skip the cvxpy reference")
    s.add_argument("--no-scaling", action="store_true", help="skip the scaling sweeps")
    s.add_argument(
        "--no-touches", action="store_true", help="skip the several-touch timings (touch rig)"
    )
    s.add_argument(
        "--touch-rigs",
        type=nonnegative_int,
        default=0,
        help="also time the several-touch episode batched over this many rigs (e.g. 40; "
        "0: off, the default: building 40 rigs takes about a minute)",
    )
    s.add_argument("--plot", default=None, help="folder for the scaling figure")
    s.set_defaults(func=_cmd_bench)
    return s


def add_commands(sub: Any) -> None:
    """Register ``bench`` (the earlier name of :func:`add_parser`)."""
    add_parser(sub)


#: the experiments' common interface: ``run(**kw) -> dict``, ``format(res) -> str``
run = run_bench
format = format_bench  # noqa: A001
