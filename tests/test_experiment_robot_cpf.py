"""Tests for scope_torch.experiments.robot_cpf: run -> dict, format, add_parser."""

from __future__ import annotations

import argparse
import json

import pytest
from helpers import SMALL_ROBOT_CPF

from scope_torch.cpf_robot import RobotCPFConfig
from scope_torch.experiments.robot_cpf import (
    EVAL_LINKS,
    add_parser,
    default_eval_config,
    format,
    run,
)

pytestmark = pytest.mark.usefixtures("one_thread")


def test_noisy_contacts_stay_close(panda):
    """Franka-like torque noise on links 5-7 and the hand: one noisy residual sample gives a
    few centimetres at most; the simulator's 100-sample contact window well under one."""
    res = run(trials=8, seed=0, config=SMALL_ROBOT_CPF, measurement="sample")
    print(format(res))
    assert res["trials"] == 8 and set(res["per_link"]) <= set(EVAL_LINKS)
    assert res["median_error_cm"] < 3.0
    text = format(res)
    assert "mean (cm)" in text and "all" in text and "one residual sample" in text
    cfg = RobotCPFConfig(**{**SMALL_ROBOT_CPF.__dict__, "qp_scale": 1.0, "gain_std": 0.02})
    win = run(trials=8, seed=0, config=cfg)
    print(format(win))
    assert win["measurement"] == "window" and "contact window" in format(win)
    assert win["median_error_cm"] < 1.0
    with pytest.raises(ValueError, match="measurement must be one of"):
        run(trials=2, measurement="mean")
    assert default_eval_config("window").qp_scale == 1.0
    assert default_eval_config("sample") == RobotCPFConfig()
    assert default_eval_config("window", window_sigma="std") == RobotCPFConfig()


def test_add_parser_runs_the_experiment(tmp_path, capsys):
    """The experiment's own command gives the JSON of run() with the same arguments."""
    p = argparse.ArgumentParser()
    add_parser(p.add_subparsers())
    out = tmp_path / "cpf.json"
    args = p.parse_args(["cpf", "--trials", "2", "--seed", "3", "--json", str(out)])
    assert args.func(args) == 0
    assert "CPF on the robot's links" in capsys.readouterr().out
    got = json.loads(out.read_text())
    want = run(2, 3)
    assert got["trials"] == 2 and got["seed"] == 3 and got["measurement"] == "window"
    # one code path, the same seed: the same errors (floats through JSON round-trip exactly)
    assert got["mean_error_cm"] == want["mean_error_cm"]
    assert [t["link"] for t in got["per_trial"]] == [t["link"] for t in want["per_trial"]]
