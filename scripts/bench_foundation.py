"""Timings of the foundation pieces (issue 2 figures): FK + Jacobian, SDF queries, object
loading cold and from cache, and the rigid-body dynamics. Medians after a warm-up.

    python scripts/bench_foundation.py [--threads 1] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time

import torch

from scope_torch.objects import load_object
from scope_torch.robot import load_robot


def median_time(fn, repeats: int = 5) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    out: dict[str, float] = {"threads": args.threads}
    robot = load_robot("panda")
    gen = torch.Generator().manual_seed(0)
    u = torch.rand(10_000, 7, dtype=torch.float64, generator=gen)
    q = robot.lower + (robot.upper - robot.lower) * u
    for dt, name in ((torch.float64, "f64"), (torch.float32, "f32")):
        qq = q.to(dt)
        out[f"fk_jacobian_10k_{name}_ms"] = 1e3 * median_time(
            lambda qq=qq: robot.forward_kinematics_and_jacobian(qq)
        )
    q1k = q[:1000]
    qd = torch.randn(1000, 7, dtype=torch.float64, generator=gen)
    out["mass_matrix_1k_ms"] = 1e3 * median_time(lambda: robot.mass_matrix(q1k))
    out["inverse_dynamics_1k_ms"] = 1e3 * median_time(lambda: robot.inverse_dynamics(q1k, qd, qd))
    with tempfile.TemporaryDirectory() as cache:
        t0 = time.perf_counter()
        obj = load_object("wrench", cache_dir=cache)
        out["wrench_load_cold_s"] = time.perf_counter() - t0
        out["wrench_load_cached_s"] = median_time(lambda: load_object("wrench", cache_dir=cache))
    pts = (torch.rand(100_000, 3, dtype=torch.float64, generator=gen) - 0.5) * 0.12
    for dt, name in ((torch.float64, "f64"), (torch.float32, "f32")):
        pp = pts.to(dt)
        out[f"sdf_grad_100k_{name}_ms"] = 1e3 * median_time(lambda pp=pp: obj.sdf(pp))

    def with_backward() -> None:
        x = pts.clone().requires_grad_(True)
        d, _ = obj.sdf(x)
        d.sum().backward()

    out["sdf_grad_backward_100k_f64_ms"] = 1e3 * median_time(with_backward)
    for k, v in out.items():
        print(f"{k:34s} {v:10.3f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
