"""scope_torch.experiments.bench: a tiny run gives the keys users read, with its seed and
options."""

from __future__ import annotations

import argparse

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
    assert "one SCOPE trial" in bench.format(r)


def test_add_parser_options():
    p = argparse.ArgumentParser()
    s = bench.add_parser(p.add_subparsers())
    opts = {o for a in s._actions for o in a.option_strings}
    assert {"--quick", "--no-reference", "--no-scaling", "--chunk", "--device"} <= opts
    assert {"--seed", "--json", "--quiet", "--threads", "--trials"} <= opts
    assert "--truth" not in opts and "--object" not in opts
