"""scope_torch.experiments.bench: a tiny run gives the keys users read, with its seed and
options."""

from __future__ import annotations

import argparse
import math
import statistics

import pytest

from scope_torch.experiments import bench

pytestmark = pytest.mark.usefixtures("one_thread")


def test_tiny_run_keys_and_format():
    r = bench.run(
        threads=1,
        quick=True,
        trials=2,
        n_os=1,
        n_cs=2,
        repeats=1,
        nnls_batch=200,
        chunk=0,
        reference=False,
        scaling=False,
        touch_rigs=2,
    )
    for k in ("scope_trial_s", "speedup", "speedup_batched", "batched_trials_per_s", "threads"):
        assert k in r, k
    assert r["threads"] == 1 and r["speedup"] is None and r["batched_trials_per_s"] > 0
    from scope_torch import fast

    fast_keys = {"fast.cone_fit"} if fast.enabled() else set()
    assert set(r["nnls_per_s"]) == {"cone_nnls_from_frame", "nnls"} | fast_keys
    assert r["fast"]["available"] == fast.available() and r["fast"]["kernel_threads"] == 1
    assert fast._threads[0] is None  # --threads set the kernel count for the run only
    if fast.enabled():
        assert r["fast_same_particles"] is True  # the eager trial kept the same particles
        assert r["kernel_thread_sweep"]["threads"][0] == 1
    assert r["seed"] == 0 and r["options"]["reference"] is False and r["options"]["trials"] == 2
    text = bench.format(r)
    assert "one SCOPE trial" in text
    # several touches, in the same run as the trial: times and multiples of it
    tc = r["touches"]
    one = r["scope_trial_s"]
    assert tc["single_trial_s"] == one and tc["touches"] == 3 and tc["candidates"] == 8
    assert tc["rig_build"]["s"] > 0
    assert math.isclose(tc["rig_build"]["x_trial"], tc["rig_build"]["s"] / one)
    u = tc["update"]
    assert u["k"] == list(range(1, u["hits"] + 1)) and len(u["s"]) == u["hits"] <= 3
    for s_, q in zip(u["s"], u["x_trial"], strict=True):
        assert math.isclose(q, s_ / one)
    ep = tc["episode"]
    assert len(ep["update_s"]) == 3 and len(ep["select_s"]) == 2
    assert math.isclose(ep["s"], sum(ep["update_s"]) + sum(ep["select_s"]) + sum(ep["plan_s"]))
    assert math.isclose(tc["select"]["s"], statistics.median(ep["select_s"]))
    import scope_torch

    if hasattr(scope_torch, "plan_touches"):
        assert tc["plan"]["k"] == 8 and tc["plan"]["s"] > 0 and len(ep["plan_s"]) == 2
        assert ep["planned"] is True and "planning call (plan_touches" in text
    else:
        assert tc["plan"] == "unavailable" and "planning call: unavailable" in text
    bt = tc["batch"]
    assert bt["rigs"] == 2 and len(bt["episode"]["update_s_per_rig"]) == 3
    assert math.isclose(bt["episode"]["x_trial"], bt["episode"]["s_per_rig"] / one)
    assert "rig build" in text and "batched over 2 rigs" in text


def test_add_parser_options():
    p = argparse.ArgumentParser()
    s = bench.add_parser(p.add_subparsers())
    opts = {o for a in s._actions for o in a.option_strings}
    assert {"--quick", "--no-reference", "--no-scaling", "--chunk", "--device"} <= opts
    assert {"--no-touches", "--touch-rigs"} <= opts
    assert s.parse_args(["--touch-rigs", "40"]).touch_rigs == 40
    with pytest.raises(SystemExit):
        s.parse_args(["--touch-rigs", "-1"])
    with pytest.raises(ValueError, match="touch_rigs must be an integer >= 0"):
        bench.run(touch_rigs=-1)
    assert {"--seed", "--json", "--quiet", "--threads", "--trials"} <= opts
    assert "--truth" not in opts and "--object" not in opts
