"""scope_torch.experiments.train_prior and .prior: train a tiny prior, evaluate it on held-out
trials (a training seed is refused), format, the CLI."""

from __future__ import annotations

import json
import math

import pytest
from helpers import TINY_MDN

from scope_torch.cli import main
from scope_torch.experiments import prior, train_prior

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    d = tmp_path_factory.mktemp("prior")
    res = train_prior.run(4, d / "p.pt", seed=0, epochs=2, val_events=2, config=TINY_MDN)
    assert res["seed"] == 0 and res["streams"] and math.isfinite(res["val_nll"])
    assert "checkpoint: " in train_prior.format(res)
    return d / "p.pt"


def test_eval_prior_and_format(checkpoint):
    res = prior.run(checkpoint, trials=2, seed=10_000, n_opp=3, n_os=2, n_cs=4, n_clp=8)
    assert set(res) >= {"uniform", "learned", "trials", "seed", "options", "nll_truth"}
    assert res["trials"] == 2 and res["options"]["overrides"] == {"n_os": 2, "n_cs": 4, "n_clp": 8}
    assert math.isfinite(res["learned"]["e_agg"]) and math.isfinite(res["uniform"]["e_agg"])
    assert "learned" in prior.format(res)
    with pytest.raises(ValueError, match="held out"):
        prior.run(checkpoint, trials=1, seed=0)


def test_cli(checkpoint, tmp_path, capsys):
    out = tmp_path / "g.json"
    argv = ["eval", "prior", "--checkpoint", str(checkpoint), "--trials", "1", "--n-os", "1"]
    assert main([*argv, "--n-cs", "2", "--quiet", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["seed"] == 10_000 and res["n_opp"] == 5
    assert main([*argv, "--seed", "0"]) == 2
    assert "not held out" in capsys.readouterr().err
