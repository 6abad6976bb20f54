"""Record the library's outputs on fixed seeds, and compare a later tree against the record.

A refactor changes no result: run ``record`` before it, ``compare`` after each step.

    python scripts/identity_check.py record  --out /tmp/ident.pt [--only robot,cpf_robot]
    python scripts/identity_check.py compare --ref /tmp/ident.pt [--only ...]

Sections: robot (kinematics, Jacobians, wrench maps, dynamics, IK), observer (residual of a
simulated contact trajectory), cpf_robot (the robot-link CPF), cpfgrasp (CPFGrasp beliefs),
scope (SCOPE poses, particles, history), refine (SCOPE with the default refinement), prior
(a tiny trained MDN prior: samples, log-probabilities, SCOPE with it), touches (two touch
rigs' events and SCOPE with memory over four touches: search and chains). Integer tensors
(indices, the decisions) must be equal; floats within ``--atol`` (default 1e-9), relative to
max(1, |value|). Only public API calls, at their one import path each.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from typing import Any

import torch

SECTIONS = ("robot", "observer", "cpf_robot", "cpfgrasp", "scope", "refine", "prior", "touches")


def _flat(prefix: str, x: Any, out: dict[str, torch.Tensor]) -> None:
    if hasattr(x, "to_dict") and not isinstance(x, dict):  # a typed record: its flat keys
        x = x.to_dict()
    if isinstance(x, torch.Tensor):
        out[prefix] = x.detach().cpu().clone()
    elif isinstance(x, dict):
        for k, v in x.items():
            _flat(f"{prefix}.{k}", v, out)
    elif isinstance(x, (list, tuple)):
        for i, v in enumerate(x):
            _flat(f"{prefix}[{i}]", v, out)
    elif isinstance(x, bool | int | float):
        out[prefix] = torch.tensor(x)


def _robot() -> dict[str, Any]:
    import scope_torch as st

    out: dict[str, Any] = {}
    for name in ("panda", "panda_poker"):
        r = st.load_robot(name)
        g = torch.Generator().manual_seed(0)
        q = r.sample_configurations(8, generator=g)
        qd = torch.randn(8, 7, generator=g, dtype=q.dtype)
        qdd = torch.randn(8, 7, generator=g, dtype=q.dtype)
        w = torch.randn(8, 6, generator=g, dtype=q.dtype)
        tau = r.joint_torques_from_ee_wrench(q, w)
        out[name] = {
            "q": q,
            "fk": r.forward_kinematics(q),
            "jac": r.jacobian(q),
            "tau": tau,
            "wrench_back": r.ee_wrench_from_joint_torques(q, tau),
            "H": r.mass_matrix(q),
            "C": r.coriolis_matrix(q, qd),
            "g": r.gravity_torques(q),
            "id": r.inverse_dynamics(q, qd, qdd),
            "links": r.link_poses(q),
        }
    return out


def _observer() -> dict[str, Any]:
    import scope_torch.observer as ob
    from scope_torch import load_robot
    from scope_torch.sim.proprioception import simulate_contact_trajectory

    r = load_robot("panda")
    q0 = torch.tensor([0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8], dtype=torch.float64)
    gen = torch.Generator().manual_seed(0)
    tr = simulate_contact_trajectory(r, q0, 0.4, tau_noise_std=0.05, generator=gen)
    gamma, wrench = ob.measurement_from_joint_data(r, tr.t, tr.q, tr.qd, tr.tau_motor)
    return {"gamma": gamma, "wrench": wrench, "q": tr.q}


def _cpf_robot() -> dict[str, Any]:
    from scope_torch.experiments.robot_cpf import run

    res = run(trials=4, seed=0)
    return {k: v for k, v in res.items() if "elapsed" not in k and "time" not in k}


def _cpfgrasp() -> dict[str, Any]:
    import scope_torch as st

    out = {}
    for seed in (0, 1):
        poke = st.sim.sample_poke_event(obj="hex_key", seed=seed)
        bel = st.CPFGrasp(st.CPFConfig()).run(
            poke.measurement, generator=torch.Generator().manual_seed(seed)
        )
        out[str(seed)] = {
            "indices": bel.indices,
            "costs": bel.costs,
            "log_weights": bel.log_weights,
            "points_world": bel.points_world,
            "forces_world": bel.forces_world,
        }
    return out


def _scope_out(res: Any) -> dict[str, Any]:
    o: dict[str, Any] = {"estimate": res.estimate()}
    for k in ("poker", "tool"):
        o[k] = {
            "xzt": res.poses[k].xzt,
            "log_weights": res.poses[k].log_weights,
            "particles": res.particles[k],
            "contact_indices": res.contacts[k].indices,
            "contact_costs": res.contacts[k].costs,
        }
    o["history"] = res.history
    return o


def _events(n: int = 2) -> list[Any]:
    import scope_torch as st

    return [st.sim.sample_dual_arm_event(tool="wrench", poker="poker", seed=s) for s in range(n)]


def _scope() -> dict[str, Any]:
    import scope_torch as st

    return {
        str(i): _scope_out(st.Scope(st.ScopeConfig()).run(e, seed=i))
        for i, e in enumerate(_events())
    }


def _refine() -> dict[str, Any]:
    import scope_torch as st
    from scope_torch.refine import RefineConfig

    cfg = st.ScopeConfig(refine=RefineConfig(), n_os=4)
    return {str(i): _scope_out(st.Scope(cfg).run(e, seed=i)) for i, e in enumerate(_events())}


def _prior() -> dict[str, Any]:
    import scope_torch as st
    from scope_torch import priors

    tmp = Path(tempfile.mkdtemp())
    events = st.sim.sample_dual_arm_events(6, seed=0)
    data = priors.PriorDataset.from_events(events, path=tmp / "train.npz")
    model = priors.MDNPrior(priors.MDNConfig(n_components=3, hidden=16, layers=1), seed=0)
    priors.train_prior(model, data, epochs=5, lr=1e-2, batch_size=3, seed=0)
    ctx = {"event": data.events[:2], "object": "tool"}
    s = model.sample(6, ctx, torch.Generator().manual_seed(4))
    cfg = st.ScopeConfig(n_os=4)
    res = st.Scope(cfg, prior=model).run_batch(data.events[:2], seed=1)
    return {"sample": s, "log_prob": model.log_prob(s, ctx), "scope": _scope_out(res)}


def _touches() -> dict[str, Any]:
    """Several touches on two touch rigs (the rig's first poke, then fixed candidates, hits and
    misses): the touch events, and SCOPE with memory over them (the filter, the pose search
    and its posterior chains)."""
    import scope_torch as st
    from scope_torch.events import stack_events
    from scope_torch.pose_search import PoseSearchConfig

    rigs = [st.sim.TouchRig(tool="wrench", poker="poker", seed=s) for s in (5, 6)]
    seq = [None, 3, 11, 17]
    events = [stack_events([r.touch(i) for r in rigs]) for i in seq]
    out: dict[str, Any] = {
        f"event{k}": {
            "miss": torch.as_tensor(e.miss),
            **{
                f"{arm}_{f}": getattr(getattr(e, arm), f)
                for arm in ("poker", "tool")
                for f in ("wrench", "T_world_ee", "q")
            },
            "path": e.poker.path,
        }
        for k, e in enumerate(events)
    }
    res = st.Scope(st.ScopeConfig(search=PoseSearchConfig(chain_steps=60))).run_sequence(
        events, seed=3
    )
    out["scope"] = _scope_out(res)
    out["posterior"] = res.posterior
    out["search"] = res.search
    return out


RUN = {
    "robot": _robot,
    "observer": _observer,
    "cpf_robot": _cpf_robot,
    "cpfgrasp": _cpfgrasp,
    "scope": _scope,
    "refine": _refine,
    "prior": _prior,
    "touches": _touches,
}


def record(only: tuple[str, ...]) -> dict[str, torch.Tensor]:
    torch.set_num_threads(1)
    out: dict[str, torch.Tensor] = {}
    for name in only:
        _flat(name, RUN[name](), out)
    return out


def compare(ref: dict[str, torch.Tensor], new: dict[str, torch.Tensor], atol: float) -> int:
    bad = 0
    timing = ("elapsed", "refine_s", "time")  # wall times are not results
    ref = {k: v for k, v in ref.items() if not any(t in k for t in timing)}
    new = {k: v for k, v in new.items() if not any(t in k for t in timing)}
    for k in sorted(set(ref) | set(new)):
        if k not in new or k not in ref:
            print(f"MISSING {k}: {'new' if k not in new else 'reference'} lacks it")
            bad += 1
            continue
        a, b = ref[k], new[k]
        if a.shape != b.shape:
            print(f"SHAPE {k}: {tuple(a.shape)} vs {tuple(b.shape)}")
            bad += 1
        elif not a.is_floating_point():
            if not torch.equal(a, b):
                n = int((a != b).sum())
                print(f"DECISION {k}: {n} of {a.numel()} entries differ")
                bad += 1
        else:
            d = ((a.double() - b.double()).abs() / a.double().abs().clamp(min=1.0)).nan_to_num(0)
            err = float(d.max()) if d.numel() else 0.0
            if err > atol or bool((a.isnan() != b.isnan()).any()):
                print(f"VALUE {k}: max relative difference {err:.3e}")
                bad += 1
    print(f"{len(ref)} outputs compared, {bad} differ (atol {atol:g})")
    return 1 if bad else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("mode", choices=("record", "compare"))
    p.add_argument("--out", default=None)
    p.add_argument("--ref", default=None)
    p.add_argument("--only", default=",".join(SECTIONS))
    p.add_argument("--atol", type=float, default=1e-9)
    a = p.parse_args(argv)
    only = tuple(s for s in a.only.split(",") if s)
    unknown = set(only) - set(SECTIONS)
    if unknown:
        p.error(f"--only: unknown sections {sorted(unknown)}; choose from {SECTIONS}")
    new = record(only)
    if a.mode == "record":
        torch.save(new, a.out or "identity.pt")
        print(f"recorded {len(new)} outputs of {only} to {a.out or 'identity.pt'}")
        return 0
    ref = torch.load(a.ref, weights_only=True)
    ref = {k: v for k, v in ref.items() if k.split(".")[0].split("[")[0] in only}
    return compare(ref, new, a.atol)


if __name__ == "__main__":
    sys.exit(main())
