"""``scope-torch eval touches``: the several-touch evaluation end to end on a tiny case."""

from __future__ import annotations

import json

import pytest

from scope_torch.cli import main
from scope_torch.experiments import touches
from scope_torch.scope import ScopeConfig


def test_touches_rows_per_policy_and_touch(tmp_path):
    cfg = ScopeConfig(n_os=2, n_cs=4, n_opp=4)
    res = touches.run(
        trials=2,
        touches=2,
        policies=("info_gain", "random"),
        seed=7,
        candidates=8,
        config=cfg,
        plot_dir=tmp_path,
    )
    assert set(res["policies"]) == {"info_gain", "random"}
    for p in res["policies"].values():
        rows = p["per_touch"]
        assert [r["k"] for r in rows] == [1, 2]
        for r in rows:
            assert r["e_agg"] >= 0 and 0 <= r["right_mode"] <= 1 and 0 <= r["miss_rate"] <= 1
            assert r["tool"]["rot_deg"] >= 0 and r["poker"]["trans_cm"] >= 0
        assert rows[0]["select_s"] == 0.0 and rows[1]["select_s"] > 0
        assert len(p["e_agg_trials"]) == 2 and len(p["e_agg_trials"][0]) == 2
    # both policies start from the same rigs and the same first touch
    a, b = (res["policies"][k]["e_agg_trials"] for k in ("info_gain", "random"))
    assert [t[0] for t in a] == [t[0] for t in b]
    assert (tmp_path / "touches.png").read_bytes()[:4] == b"\x89PNG"
    text = touches.format(res)
    assert "policy info_gain" in text and "right mode" in text


def test_touches_cli_options_and_errors(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["eval", "touches", "--touches", "0"])
    assert "argument --touches: must be an integer >= 1" in capsys.readouterr().err
    assert main(["eval", "touches", "--policy", "greedy", "--trials", "1"]) == 2
    assert "--policy: choose among" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", "touches", "--help"])
    out = capsys.readouterr().out
    assert "--touches" in out and "--policy" in out and "--measurement" not in out
    path = tmp_path / "t.json"
    rc = main(
        [
            "eval",
            "touches",
            "--trials",
            "1",
            "--touches",
            "1",
            "--policy",
            "random",
            "--candidates",
            "4",
            "--quiet",
            "--json",
            str(path),
        ]
    )
    assert rc == 0 and json.loads(path.read_text())["touches"] == 1


def test_touches_cli_chain_steps(tmp_path, capsys):
    """--chain-steps reaches PoseSearchConfig (recorded in the options); bad values and the
    combination with --no-search are refused before any rig is built."""
    assert main(["eval", "touches", "--trials", "1", "--chain-steps", "-1"]) == 2
    assert "--chain-steps must be >= 0" in capsys.readouterr().err
    assert main(["eval", "touches", "--trials", "1", "--no-search", "--chain-steps", "5"]) == 2
    assert "--chain-steps needs the search" in capsys.readouterr().err
    path = tmp_path / "c.json"
    args = ["eval", "touches", "--trials", "1", "--touches", "1", "--policy", "random"]
    rc = main([*args, "--candidates", "4", "--quiet", "--chain-steps", "0", "--json", str(path)])
    opts = json.loads(path.read_text())["options"]
    assert rc == 0 and opts["chain_steps"] == 0 and opts["search"] is True


def test_touches_fixed_planner_oracle_stop_and_reseed():
    """The new options on a tiny case: the rig's fixed candidates, the evaluation-only oracle,
    the stop rule and the reseeding, with their JSON keys."""
    cfg = ScopeConfig(n_os=2, n_cs=4, n_opp=4)
    res = touches.run(
        trials=1,
        touches=2,
        policies=("oracle",),
        seed=3,
        candidates=4,
        config=cfg,
        planner="fixed",
        stop_sd=(50.0, 90.0),
        reseed=1,
    )
    assert res["options"]["planner"] == "fixed" and res["options"]["reseed"] == 1
    r = res["policies"]["oracle"]
    for row in r["per_touch"]:
        assert 0 <= row["edge_hit_rate"] <= 1 and 0 <= row["within_threshold"] <= 1
        assert row["plan_s"] >= 0 and set(row["sd_tool"]) == {"x_mm", "z_mm", "theta_deg"}
    assert r["per_touch"][0]["plan_s"] == 0.0
    t = r["touches_to_threshold"]
    assert len(t["per_trial"]) == 1 and 0 <= t["reached"] <= 1
    # a wide threshold: the stop comes at the first touch with a posterior, i.e. touch 2
    assert r["stop"]["touches_used"] == [2]
    rs = r["reseed"]
    assert rs["seeds"] == 1 and [x["k"] for x in rs["per_touch"]] == [1, 2]
    assert all(x["median_range"] == 0.0 for x in rs["per_touch"])  # one seed: no range
    text = touches.format(res)
    assert "touches to 5 mm / 3 deg" in text and "reseeded x 1" in text
    with pytest.raises(ValueError, match="planner must be one of"):
        touches.run(trials=1, touches=1, planner="nominal")
