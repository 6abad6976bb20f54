"""Experiments in chunks on a local Ray (2 CPUs): the same per-trial results as the serial
chunked run, merges that agree with statistics recomputed from the per-trial values, chunks
whose simulated inputs are the whole run's, and a failing chunk retried, then named."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

ray = pytest.importorskip("ray")

from scope_torch import sim  # noqa: E402
from scope_torch.cli import main  # noqa: E402
from scope_torch.cpf import CPFConfig  # noqa: E402
from scope_torch.experiments import cluster, cpfgrasp  # noqa: E402


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    yield
    ray.shutdown()


KW = dict(trials=4, seed=3, obj="hex_key", config=CPFConfig(n_steps=3))


def test_poke_events_of_a_chunk_are_the_whole_runs():
    # the inputs of chunk [2, 4) are events 2, 3 of the whole batch (event i of a stream
    # depends only on (seed, i); only the batch size differs: 1e-12 relative)
    whole = sim.sample_poke_events(4, seed=3)
    part = sim.sample_poke_events(2, seed=3, first=2)
    close = dict(rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(whole.measurement.wrench[2:], part.measurement.wrench, **close)
    torch.testing.assert_close(whole.truth.contact_point[2:], part.truth.contact_point, **close)
    with pytest.raises(ValueError, match="first"):
        sim.sample_poke_events(1, seed=3, first=-1)


def test_chunk_bounds_and_pool():
    assert cluster.chunk_bounds(7, 3) == [(0, 3), (3, 3), (6, 1)]
    with pytest.raises(ValueError, match="chunk"):
        cluster.chunk_bounds(4, 0)
    x = np.random.default_rng(0).normal(size=11)
    parts = [
        (len(p), float(p.mean()), float(p.std(ddof=1)) if len(p) > 1 else 0.0)
        for p in (x[:4], x[4:5], x[5:])
    ]
    m, s = cluster.pool(parts)
    assert m == pytest.approx(x.mean(), abs=1e-12)
    assert s == pytest.approx(x.std(ddof=1), abs=1e-12)


def test_cpfgrasp_on_ray_equals_serial_chunks(local_ray):
    torch.set_num_threads(1)  # the Ray workers run on one thread (OMP_NUM_THREADS=1)
    here, f1 = cluster.chunked(cpfgrasp.run, KW, address=None, chunk=2, merge=cpfgrasp.merge)
    onray, f2 = cluster.chunked(cpfgrasp.run, KW, address="local", chunk=2, merge=cpfgrasp.merge)
    assert f1 == f2 == []
    assert onray["chunking"]["chunks"] == [[0, 2], [2, 2]] and onray["trials"] == 4
    # the same code on the same inputs and one thread in another process: equal up to float
    # rounding (1e-9 mm, far below the filter's mm-scale errors); decisions exact
    assert onray["inconsistent_trials"] == here["inconsistent_trials"]
    for a, b in zip(here["per_trial"], onray["per_trial"], strict=True):
        for k in ("mean_error_mm", "best_error_mm", "spread_mm", "best_cost"):
            assert abs(a[k] - b[k]) <= 1e-9 * (1 + abs(a[k])), k
    # the merge against statistics recomputed here from the per-trial values
    v = np.array([p["mean_error_mm"] for p in onray["per_trial"]])
    assert onray["mean_error_mm"] == pytest.approx(v.mean(), rel=1e-12)
    assert onray["std_error_mm"] == pytest.approx(v.std(ddof=1), rel=1e-12)
    assert onray["median_error_mm"] == pytest.approx(np.sort(v)[1], rel=1e-12)  # torch: lower
    bad = [i for i, p in enumerate(onray["per_trial"]) if p["best_cost"] > cpfgrasp.CONSISTENT_COST]
    assert onray["inconsistent_trials"] == bad
    # one chunk of the whole run is the unchunked run
    whole = cpfgrasp.run(**KW)
    one, _ = cluster.chunked(cpfgrasp.run, KW, address="local", chunk=4, merge=cpfgrasp.merge)
    for a, b in zip(whole["per_trial"], one["per_trial"], strict=True):
        assert abs(a["mean_error_mm"] - b["mean_error_mm"]) <= 1e-9 * (1 + a["mean_error_mm"])


def test_failing_chunk_is_retried_then_named(local_ray, tmp_path, monkeypatch, capsys):
    out = tmp_path / "res.json"
    argv = [
        "eval",
        "cpfgrasp",
        "--trials",
        "4",
        "--seed",
        "3",
        "--n-cs",
        "3",
        "--chunk",
        "2",
        "--ray",
        "--json",
        str(out),
    ]
    # fails on its first attempt only: Ray's retry finishes it
    monkeypatch.setenv(cluster.FAIL_ENV, "2:1")
    assert main(argv) == 0
    res = json.loads(out.read_text())
    assert res["chunking"]["missing_trials"] == [] and len(res["per_trial"]) == 4
    # fails on every attempt: named after RETRIES + 1 attempts, the other chunk kept, exit 1
    monkeypatch.setenv(cluster.FAIL_ENV, "2")
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "trials 2-3, seed 3" in err and "FAILED" in err
    res = json.loads(out.read_text())
    ch = res["chunking"]
    assert ch["missing_trials"] == [2, 3] and ch["chunks"] == [[0, 2]]
    assert f"(attempt {cluster.RETRIES + 1})" in ch["failed"][0]["error"]
    assert res["trials"] == 2 and len(res["per_trial"]) == 2


def test_bad_input_in_a_chunk_stops_the_run(local_ray):
    # a refused input is not retried: the run stops with its error, as without chunks
    with pytest.raises(ValueError, match="seed"):
        cluster.chunked(cpfgrasp.run, {**KW, "seed": -1}, address="local", chunk=2)


def test_merge_generic_pools_means_and_standard_errors():
    # touches-shaped results of three chunks vs the statistics of the pooled per-trial values
    rng = np.random.default_rng(1)
    vals = [rng.normal(3, 1, size=n) for n in (3, 1, 4)]
    flags = [rng.random(size=len(v)) < 0.5 for v in vals]

    def res(v, f):
        sem = float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else 0.0
        row = {"k": 1, "e_agg": float(v.mean()), "e_agg_sem": sem, "right_mode": float(f.mean())}
        return {
            "trials": len(v),
            "seed": 0,
            "options": {"policies": ["random"]},
            "policies": {"random": {"per_touch": [row], "e_agg_trials": [[float(x)] for x in v]}},
        }

    out = cluster.merge_generic([(len(v), res(v, f)) for v, f in zip(vals, flags, strict=True)])
    x, f = np.concatenate(vals), np.concatenate(flags)
    row = out["policies"]["random"]["per_touch"][0]
    assert out["trials"] == 8 and row["k"] == 1
    assert row["e_agg"] == pytest.approx(x.mean(), rel=1e-12)
    assert row["e_agg_sem"] == pytest.approx(x.std(ddof=1) / math.sqrt(8), rel=1e-12)
    assert row["right_mode"] == pytest.approx(f.mean(), rel=1e-12)
    assert [t[0] for t in out["policies"]["random"]["e_agg_trials"]] == list(x)


def test_merge_touches_recomputes_the_median_touches_to_threshold():
    # chunks of 3, 1 and 4 trials, budget 3 touches; None: never within the threshold
    ttt = [[1, None, 2], [3], [None, 2, 1, 1]]

    def res(t):
        return {
            "trials": len(t),
            "touches": 3,
            "seed": 0,
            "policies": {
                "random": {"touches_to_threshold": {"per_trial": t, "median": 99.0, "reached": 0.5}}
            },
        }

    out = cluster._merge_touches([(0, len(t), res(t)) for t in ttt])
    t = out["policies"]["random"]["touches_to_threshold"]
    assert t["per_trial"] == [1, None, 2, 3, None, 2, 1, 1]
    # by hand: 1 1 1 2 2 3 4 4 (the two unreached as 4 = budget + 1): median (2 + 2) / 2
    assert t["median"] == 2.0


def test_missing_ray_is_one_line(monkeypatch, capsys):
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    assert main(["eval", "cpfgrasp", "--trials", "1", "--ray"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == f"scope-torch eval cpfgrasp: error: {cluster.RAY_HINT}"


def test_train_prior_events_on_ray_are_the_serial_ones(local_ray, tmp_path):
    from scope_torch.experiments import train_prior
    from scope_torch.io import load_events

    kw = dict(events=3, val_events=2, seed=5, epochs=1, batch_size=4)
    a = train_prior.run(out=tmp_path / "a" / "prior.pt", **kw)
    b = train_prior.run(out=tmp_path / "b" / "prior.pt", ray="local", chunk=2, **kw)
    assert b["chunking"]["failed"] == [] and b["chunking"]["train"]["chunks"] == [[0, 2], [2, 1]]
    assert a["streams"] == b["streams"]
    # event i of a stream does not depend on the others: the saved training and validation
    # events are the serial run's (the same draws and arithmetic per event; only the batch
    # size differs, which may reorder a batched reduction: 1e-12 relative)
    for name in ("prior_train_seed5.npz", "prior_val_seed6.npz"):
        ea, eb = load_events(tmp_path / "a" / name), load_events(tmp_path / "b" / name)
        for arm in ("poker", "tool"):
            for f in ("T_world_ee", "wrench", "wrench_cov", "gripper_width"):
                torch.testing.assert_close(
                    getattr(getattr(ea, arm), f),
                    getattr(getattr(eb, arm), f),
                    rtol=1e-12,
                    atol=1e-15,
                )
            torch.testing.assert_close(
                ea.truth.T_ee_obj[arm], eb.truth.T_ee_obj[arm], rtol=1e-12, atol=1e-15
            )
        assert ea.info["seed"] == eb.info["seed"]
    assert a["val_nll"] == pytest.approx(b["val_nll"], rel=1e-9)


def test_ablation_and_refine_chunks_merge_to_the_statistics_of_their_trials():
    # in chunks here (no Ray): each merged row against its own per-trial values; E_agg is
    # linear in the column means, so the row's E_agg is the mean of the per-trial E_agg
    from scope_torch.experiments import ablation, refine
    from scope_torch.experiments.scope_rows import COLUMNS

    kw = dict(trials=3, seed=2, n_os=1, n_opp=3, n_clp=5)
    res, failed = cluster.chunked(ablation.run, kw, address=None, chunk=2, merge=ablation.merge)
    assert failed == [] and res["trials"] == 3 and res["chunking"]["chunks"] == [[0, 2], [2, 1]]
    for row in res["rows"]:
        for c in COLUMNS:
            v = np.array(row["per_trial"][c])
            assert len(v) == 3
            assert row[c]["mean"] == pytest.approx(v.mean(), rel=1e-12)
            assert row[c]["std"] == pytest.approx(v.std(ddof=1), rel=1e-12)
        assert row["e_agg"] == pytest.approx(np.mean(row["e_agg_per_trial"]), rel=1e-9)
    # refine's rows have no per-trial columns: pooled from the chunks' means and stds
    res, _ = cluster.chunked(refine.run, kw, address=None, chunk=2, merge=refine.merge)
    for name in ("base", "refined"):
        row = res[name]
        assert len(row["e_agg_per_trial"]) == 3 and row["trials"] == 3
        assert row["e_agg"] == pytest.approx(np.mean(row["e_agg_per_trial"]), rel=1e-9)
    assert res["e_agg_ratio"] == pytest.approx(res["refined"]["e_agg"] / res["base"]["e_agg"])


def test_robot_cpf_chunks_merge_to_the_statistics_of_their_trials():
    from scope_torch.experiments import robot_cpf

    kw = dict(trials=3, seed=4, measurement="sample")
    res, _ = cluster.chunked(robot_cpf.run, kw, address=None, chunk=2, merge=robot_cpf.merge)
    per = res["per_trial"]
    v = np.array([p["mean_error_cm"] for p in per])
    assert res["trials"] == 3 and len(per) == 3
    assert res["mean_error_cm"] == pytest.approx(v.mean(), rel=1e-12)
    assert res["std_error_cm"] == pytest.approx(v.std(ddof=1), rel=1e-12)
    assert res["link_accuracy"] == pytest.approx(np.mean([p["map_link"] == p["link"] for p in per]))
    assert sum(d["trials"] for d in res["per_link_detail"].values()) == 3
