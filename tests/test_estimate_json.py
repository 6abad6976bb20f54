"""``scope-torch estimate --json``: the final estimate at the top level, with the seed and options.

Two touches (a batch of two simulated events in one file) run one after the other; the
top-level estimate must be the second touch's, not the first's.
"""

import json

import numpy as np
import pytest

import scope_torch as st
from scope_torch.cli import main


@pytest.fixture(scope="module")
def two_touch_file(tmp_path_factory):
    events = [st.sim.sample_dual_arm_event(seed=s) for s in (0, 1)]
    path = tmp_path_factory.mktemp("estimate") / "two.npz"
    st.save_events(path, st.events.stack_events(events))
    return path


def test_estimate_json_top_level(two_touch_file, tmp_path, capsys):
    out = tmp_path / "est.json"
    argv = ["estimate", "--events", str(two_touch_file), "--json", str(out)]
    assert main(argv + ["--n-os", "1", "--n-cs", "2", "--seed", "7"]) == 0
    doc = json.loads(out.read_text())
    for key in ("source", "estimate", "estimate_xzt", "seed", "options", "touches"):
        assert key in doc, key
    assert doc["seed"] == 7
    opts = doc["options"]
    assert (opts["n_os"], opts["n_cs"], opts["reduce"]) == (1, 2, "mean")
    assert opts["events"] == str(two_touch_file) and opts["bag"] is None
    assert [t["touch"] for t in doc["touches"]] == [0, 1]
    # the final estimate is the last touch's: the same numbers copied, so equal exactly
    last = doc["touches"][-1]
    assert doc["estimate"] == last["estimate"] and doc["estimate_xzt"] == last["estimate_xzt"]
    assert doc["estimate"] != doc["touches"][0]["estimate"]  # not the first touch's
    for k in ("poker", "tool"):
        assert len(doc["estimate_xzt"][k]) == 3
        T = np.asarray(doc["estimate"][k])  # a rigid T_ee_obj
        np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)
        np.testing.assert_allclose(T[3], [0, 0, 0, 1], atol=1e-12)
    assert doc["scope_config"]["n_os"] == 1 and doc["scope_config"]["n_cs"] == 2
    assert "touch 1" in capsys.readouterr().out
