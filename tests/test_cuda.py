"""SCOPE, refinement and a prior on CUDA: every estimator path follows the event's device.

Skipped where torch has no CUDA device (CI has none); run it on a GPU machine with
``.venv/bin/python -m pytest tests/test_cuda.py``. The CPU result of the same seed is the
reference for the discrete decisions only: GPU kernels sum in other orders.
"""

from __future__ import annotations

import pytest
import torch
from helpers import SMALL_SCOPE

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")


@pytest.fixture(scope="module")
def events():
    from scope_torch import sim

    return sim.sample_dual_arm_events(3, seed=5)


def _on(result, device):
    for k in ("poker", "tool"):
        assert result.poses[k].xzt.device.type == device
        assert result.contacts[k].points_world.device.type == device
        assert bool(torch.isfinite(result.poses[k].xzt).all())


def test_scope_runs_on_cuda(events):
    from scope_torch.scope import Scope, ScopeConfig

    ev = events.to(device="cuda")
    res = Scope(ScopeConfig(**SMALL_SCOPE)).run_batch(ev, seed=0)
    _on(res, "cuda")
    assert res.estimate()["tool"].shape == (3, 4, 4)


def test_refinement_runs_on_cuda(events):
    from scope_torch.refine import RefineConfig
    from scope_torch.scope import Scope, ScopeConfig

    cfg = ScopeConfig(refine=RefineConfig(steps=2, top_k=2), **SMALL_SCOPE)
    res = Scope(cfg).run_batch(events.to(device="cuda"), seed=0)
    _on(res, "cuda")


def test_box_prior_and_memory_run_on_cuda(events):
    from scope_torch.pose_prior import UniformBoxPrior
    from scope_torch.scope import Scope, ScopeConfig

    cfg = ScopeConfig(**SMALL_SCOPE)
    ev = events.to(device="cuda")
    prior = UniformBoxPrior.from_config(cfg)
    g = torch.Generator(device="cuda").manual_seed(0)
    x = prior.sample(5, {"event": ev, "object": "tool"}, g)
    assert x.device.type == "cuda"
    sc = Scope(cfg, prior=prior)
    first = sc.run_batch(ev, seed=0)
    second = sc.run_batch(ev, seed=1, init=first)  # memory over two touches (and the pose search)
    _on(second, "cuda")
    assert len(second.events) == 2
