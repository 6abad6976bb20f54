"""scope_torch.experiments.refine: base and refined SCOPE on the same trials (the base row is a
plain SCOPE run's), timed without touching scope_torch.refine, format, add_parser."""

from __future__ import annotations

import math

import pytest
from helpers import SMALL_SCOPE

from scope_torch import metrics
from scope_torch import refine as refine_module
from scope_torch.experiments.common import sample_events
from scope_torch.experiments.refine import format, run
from scope_torch.experiments.scope_rows import summary_row
from scope_torch.refine import RefineConfig
from scope_torch.scope import Scope, ScopeConfig

pytestmark = pytest.mark.usefixtures("one_thread")


def test_eval_refine_and_format():
    hook = refine_module.refine_kept
    res = run(trials=2, seed=1, refine_config=RefineConfig(steps=2), repeats=2, **SMALL_SCOPE)
    assert refine_module.refine_kept is hook  # no monkeypatching
    assert set(res) >= {"base", "refined", "time_ratio", "trials", "seed", "options"}
    assert res["trials"] == 2 and res["seed"] == 1 and res["options"]["overrides"] == SMALL_SCOPE
    for name in ("base", "refined"):
        assert math.isfinite(res[name]["e_agg"])
        assert set(res[name]) >= {"poker_trans_cm", "tool_rot_deg", "e_agg", "elapsed_s"}
    assert res["time_ratio"] > 0 and res["refine_s"] >= 0
    assert len(res["refined"]["elapsed_all_s"]) == 2
    assert res["refined"]["elapsed_s"] == min(res["refined"]["elapsed_all_s"])
    assert res["refine_score_after"] <= res["refine_score_before"]
    ev = sample_events(2, 1)
    out = Scope(ScopeConfig(**SMALL_SCOPE)).run_batch(ev, seed=1)
    want = summary_row(metrics.pose_errors(out, ev.truth), out.radius_of_gyration)
    assert res["base"]["e_agg"] == pytest.approx(want["e_agg"], abs=1e-9)
    text = format(res)
    assert "refined" in text and "E_agg" in text
    with pytest.raises(TypeError, match="RefineConfig"):
        run(trials=1, refine_config={"steps": 3})
