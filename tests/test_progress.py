"""scope_torch.progress: plain lines when stderr is not a terminal, a bar when it is, nothing
when quiet; the rig batch builder reports through it."""

from __future__ import annotations

import io

import pytest

from scope_torch import progress as pg


class _Clock:
    """A stand-in for time.perf_counter that advances 4 s per reading."""

    def __init__(self):
        self.t = 0.0

    def __call__(self):
        self.t += 4.0
        return self.t


def test_plain_lines_off_a_terminal(monkeypatch, capsys):
    monkeypatch.setattr(pg.time, "perf_counter", _Clock())
    assert list(pg.progress(range(6), desc="work", every=10.0)) == list(range(6))
    lines = capsys.readouterr().err.splitlines()
    # start, then an update whenever >= 10 s passed since the last line, then the end
    assert lines[0] == "work: 0/6 ..."
    assert lines[-1].startswith("work: 6/6 done in ") and lines[-1].endswith(" s")
    updates = lines[1:-1]
    assert 1 <= len(updates) <= 3 and all("left)" in u for u in updates)
    assert all(not u.startswith("work: 6/6 (") for u in updates)  # the end is not an update


def test_quiet_and_unknown_total(monkeypatch, capsys):
    assert list(pg.progress(iter(range(3)), desc="x", quiet=True)) == [0, 1, 2]
    pg.note("a note", quiet=True)
    assert capsys.readouterr().err == ""
    list(pg.progress(iter(range(3)), desc="y"))
    pg.note("a note")
    err = capsys.readouterr().err.splitlines()
    assert err == ["y: 0 ...", err[1], "a note"] and err[1].startswith("y: 3 done in ")


def test_a_bar_on_a_terminal(monkeypatch):
    class Tty(io.StringIO):
        def isatty(self):
            return True

    s = Tty()
    monkeypatch.setattr(pg.sys, "stderr", s)
    list(pg.progress(range(4), desc="bar"))
    out = s.getvalue()
    assert out.count("\r") == 4 and "[" + "#" * 30 + "] 4/4" in out and out.endswith("\n")


def test_build_touch_rigs_reports_and_refuses_a_shared_truth_seed(capsys):
    from scope_torch.sim.touch_rig import TouchRig, build_touch_rigs

    with pytest.raises(TypeError, match="truth_seed"):
        build_touch_rigs([1, 2], truth_seed=3)
    rigs = build_touch_rigs([4], n_candidates=2, desc="rigs")
    assert len(rigs) == 1 and isinstance(rigs[0], TouchRig) and rigs[0].seed == 4
    err = capsys.readouterr().err.splitlines()
    assert err[0] == "rigs: 0/1 ..." and err[-1].startswith("rigs: 1/1 done in ")
