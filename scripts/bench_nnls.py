#!/usr/bin/env python
"""Throughput of the batched NNLS solvers (problems per second).

    python scripts/bench_nnls.py                       # full run (a few minutes on 2 cores)
    python scripts/bench_nnls.py --quick               # sizes 1e4, 1e5 only
    python scripts/bench_nnls.py --threads 1 --json out.json

Measures, at m = 6, n = 8 (N_f = 8 friction-cone edges), for float32 and float64 and batch
sizes 1e4..1e6: ``cone_nnls`` (given G), ``cone_nnls_from_frame`` (given R, p) and the general
``nnls`` (on B = G E), each as the median wall time of ``--repeats`` runs after one warm-up,
with ``check=False`` as in the filter's hot loop (the KKT certificate stays on), for each
``--threads`` setting (default: torch's default intra-op thread count, then 1 -- on a shared
machine the multi-threaded numbers collapse whenever another process holds a core, because
every parallel op waits at an OpenMP barrier; the single-threaded ones do not). Also the
throughput of a Python loop over ``scipy.optimize.nnls`` on a sample (and cvxpy, if
installed, on a small one) for comparison. The problems are random contacts: rotations,
points within +-0.1 m, mu in 0.2..1.5, diagonal weights 1e-2..1e2, half the wrenches
consistent with the cone and half random.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import torch

from scope_torch.cone import (
    cone_nnls,
    cone_nnls_from_frame,
    contact_wrench_basis,
    friction_cone_edges,
)
from scope_torch.nnls import nnls


def random_rotations(B: int, g: torch.Generator, dtype) -> torch.Tensor:
    q = torch.randn(B, 4, dtype=torch.float64, generator=g)
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    R = torch.stack(
        (
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ),
        -1,
    ).reshape(B, 3, 3)
    return R.to(dtype)


def make_problems(B: int, dtype, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    R = random_rotations(B, g, torch.float64)
    p = (2 * torch.rand(B, 3, dtype=torch.float64, generator=g) - 1) * 0.1
    E = friction_cone_edges(0.2 + 1.3 * torch.rand((), generator=g).item(), 8, dtype=torch.float64)
    G = contact_wrench_basis(R, p)
    W = 10 ** (4 * torch.rand(B, 6, dtype=torch.float64, generator=g) - 2)
    w = torch.randn(B, 6, dtype=torch.float64, generator=g)
    half = B // 2
    a = torch.rand(half, 8, 1, dtype=torch.float64, generator=g)
    w[:half] = (G[:half] @ E @ a).squeeze(-1)
    cast = lambda t: t.to(dtype).contiguous()  # noqa: E731
    return {"R": cast(R), "p": cast(p), "E": cast(E), "G": cast(G), "w": cast(w), "W": cast(W)}


def timed(fn, repeats: int) -> float:
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def bench_torch(sizes, dtypes, repeats: int, nnls_max: int) -> list[dict]:
    rows = []
    threads = torch.get_num_threads()
    for dtype in dtypes:
        for B in sizes:
            P = make_problems(B, dtype)
            GE = P["G"] @ P["E"]
            cases = {
                "cone_nnls": lambda P=P: cone_nnls(P["G"], P["E"], P["w"], P["W"], check=False),
                "cone_nnls_from_frame": lambda P=P: cone_nnls_from_frame(
                    P["R"], P["p"], P["E"], P["w"], P["W"], check=False
                ),
                "cone_nnls(certify=False)": lambda P=P: cone_nnls(
                    P["G"], P["E"], P["w"], P["W"], check=False, certify=False
                ),
            }
            if B <= nnls_max:
                cases["nnls"] = lambda P=P, GE=GE: nnls(GE, P["w"], P["W"], check=False)
            for name, fn in cases.items():
                reps = repeats if not (name == "nnls" and B >= 10**6) else max(1, repeats // 2)
                with torch.no_grad():
                    t = timed(fn, reps)
                row = {
                    "solver": name,
                    "dtype": str(dtype).replace("torch.", ""),
                    "threads": threads,
                    "batch": B,
                    "seconds": t,
                    "problems_per_s": B / t,
                }
                rows.append(row)
                print(
                    f"{name:26s} {row['dtype']:8s} threads={threads} B={B:>8d}"
                    f"  {B / t / 1e6:8.3f} M problems/s  ({t * 1e3:9.1f} ms)",
                    flush=True,
                )
    return rows


def bench_scipy(n: int) -> dict | None:
    try:
        import scipy.optimize as so
    except ImportError:
        return None
    P = make_problems(n, torch.float64, seed=1)
    s = P["W"].sqrt()
    A = (s.unsqueeze(-1) * (P["G"] @ P["E"])).numpy()
    b = (s * P["w"]).numpy()
    so.nnls(A[0], b[0])
    t = time.perf_counter()
    for i in range(n):
        so.nnls(A[i], b[i])
    t = time.perf_counter() - t
    name = "scipy.optimize.nnls loop"
    print(f"{name:26s} {'float64':8s} threads=1 B={n:>8d}  {n / t / 1e6:8.3f} M problems/s")
    return {"solver": "scipy.optimize.nnls loop", "dtype": "float64", "batch": n,
            "seconds": t, "problems_per_s": n / t}  # fmt: skip


def bench_cvxpy(n: int) -> dict | None:
    try:
        import cvxpy as cp
    except ImportError:
        return None
    P = make_problems(n, torch.float64, seed=2)
    s = P["W"].sqrt()
    A = (s.unsqueeze(-1) * (P["G"] @ P["E"])).numpy()
    b = (s * P["w"]).numpy()
    t = time.perf_counter()
    for i in range(n):  # rebuilt per problem, as the reference implementation does
        x = cp.Variable(8)
        cp.Problem(cp.Minimize(cp.sum_squares(A[i] @ x - b[i])), [x >= 0]).solve()
    t = time.perf_counter() - t
    name = "cvxpy loop (rebuilt)"
    print(f"{name:26s} {'float64':8s} threads=1 B={n:>8d}  {n / t / 1e6:8.6f} M problems/s")
    return {"solver": "cvxpy loop", "dtype": "float64", "batch": n, "seconds": t,
            "problems_per_s": n / t}  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--sizes", type=float, nargs="+", default=[1e4, 1e5, 1e6])
    ap.add_argument("--dtypes", nargs="+", default=["float32", "float64"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument(
        "--threads", type=int, nargs="+", default=None, help="torch intra-op thread counts"
    )
    ap.add_argument("--nnls-max", type=float, default=1e6, help="largest batch for nnls")
    ap.add_argument("--scipy-sample", type=int, default=3000)
    ap.add_argument("--cvxpy-sample", type=int, default=50)
    ap.add_argument("--quick", action="store_true", help="sizes 1e4 and 1e5, 3 repeats")
    ap.add_argument("--json", metavar="PATH", help="write the results as JSON")
    args = ap.parse_args(argv)
    if args.quick:
        args.sizes, args.repeats = [1e4, 1e5], 3
    default_threads = torch.get_num_threads()
    if args.threads is None:
        args.threads = [default_threads] + ([1] if default_threads > 1 else [])
    sizes = [int(s) for s in args.sizes]
    dtypes = [getattr(torch, d) for d in args.dtypes]
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    info = {
        "torch": torch.__version__,
        "python": platform.python_version(),
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "torch_default_threads": default_threads,
        "loadavg_before": load,
    }
    print(" ".join(f"{k}={v}" for k, v in info.items()), flush=True)
    rows = []
    for nt in args.threads:
        torch.set_num_threads(nt)
        rows += bench_torch(sizes, dtypes, args.repeats, int(args.nnls_max))
    torch.set_num_threads(default_threads)
    for extra in (bench_scipy(args.scipy_sample), bench_cvxpy(args.cvxpy_sample)):
        if extra is not None:
            rows.append(extra)
    info["loadavg_after"] = os.getloadavg() if hasattr(os, "getloadavg") else None
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"info": info, "results": rows}, fh, indent=2)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
