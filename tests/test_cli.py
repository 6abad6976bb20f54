"""Smoke tests of the ``scope-torch`` command: info, eval, bench (tiny configs, JSON schemas),
the registry, each experiment's own options."""

import importlib.util
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from scope_torch import experiments
from scope_torch.cli import build_parser, main
from scope_torch.experiments import common, scope_rows

TINY = ["--n-os", "1", "--n-cs", "2", "--threads", "1", "--quiet"]
STAT = {"mean", "std"}
HAVE_MPL = importlib.util.find_spec("matplotlib") is not None  # the figures need it
COLS = ("poker_trans_cm", "poker_rot_deg", "tool_trans_cm", "tool_rot_deg")


@pytest.fixture(autouse=True)
def _keep_threads():
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


def _check_row(row, trials):
    for c in COLS:
        assert set(row[c]) >= STAT, c
        assert row[c]["mean"] >= 0 and row[c]["std"] >= 0
    assert isinstance(row["e_agg"], float) and row["e_agg"] > 0
    assert len(row["e_agg_per_trial"]) == trials
    assert row["trials"] == trials


def test_info(capsys):
    assert main(["info"]) == 0
    out = capsys.readouterr().out
    assert "objects" in out and "wrench" in out and "poker" in out


def test_eval_cpfgrasp_json(tmp_path, capsys):
    path = tmp_path / "cpf.json"
    rc = main(
        ["eval", "cpfgrasp", "--trials", "2", "--n-cs", "3", "--threads", "1", "--json", str(path)]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "paper (real robot)" in out and "4.36" in out
    res = json.loads(path.read_text())
    assert res["trials"] == 2 and len(res["per_trial"]) == 2
    assert res["mean_error_mm"] >= 0 and res["paper"]["mean_error_mm"] == 4.36
    assert res["config"]["n_steps"] == 3
    assert res["seed"] == 0 and res["options"]["object"] == "hex_key"


def test_eval_ablation_json_plot_quiet(tmp_path, capsys):
    path = tmp_path / "abl.json"
    plot = ["--plot", str(tmp_path / "fig")] if HAVE_MPL else []
    argv = ["eval", "ablation", "--trials", "2", "--n-opp", "4", "--n-clp", "6", *TINY]
    rc = main([*argv, "--json", str(path), *plot])
    assert rc == 0
    cap = capsys.readouterr()
    assert "sampled" not in cap.err  # --quiet: no progress bar, no messages
    assert "L_P, L_C, L_F" in cap.out and "paper (real robot)" in cap.out
    res = json.loads(path.read_text())
    assert res["experiment"] == "ablation" and res["seed"] == 0 and res["trials"] == 2
    assert res["options"]["overrides"] == {"n_os": 1, "n_cs": 2, "n_clp": 6, "n_opp": 4}
    assert res["options"]["threads"] == 1 and res["options"]["truth"] == "box"
    rows = res["rows"]
    assert isinstance(rows, list) and len(rows) == 7
    assert [r["losses"] for r in rows][-1] == ["L_P", "L_C", "L_F"]
    assert len({tuple(r["losses"]) for r in rows}) == 7
    for r in rows:
        _check_row(r, 2)
        assert set(r["paper"]) == {*COLS, "e_agg"} and set(r["paper_std"]) == set(COLS)
    for name in ("ablation.png", "results.png", "pose_samples.png") if HAVE_MPL else ():
        f = tmp_path / "fig" / name
        assert f.exists() and f.read_bytes()[:4] == b"\x89PNG"


def test_eval_sweep_json(tmp_path, capsys):
    path = tmp_path / "sweep.json"
    loud = [a for a in TINY if a != "--quiet"]
    rc = main(["eval", "sweep", "--trials", "2", *loud, "--json", str(path)])
    assert rc == 0
    cap = capsys.readouterr()
    assert "sampled 2 events" in cap.err  # without --quiet the messages go to stderr
    res = json.loads(path.read_text())
    assert res["seed"] == 0 and res["options"]["grid"] == [[10, 5], [10, 10], [20, 5], [20, 10]]
    rows = res["rows"]
    assert [(r["n_clp"], r["n_opp"]) for r in rows] == [(10, 5), (10, 10), (20, 5), (20, 10)]
    for r in rows:
        _check_row(r, 2)
        assert "paper" in r
    assert "N_clp 20, N_opp 10" in cap.out


def test_extended_grid_reaches_80_and_40():
    g = scope_rows.extended_grid()
    assert set(scope_rows.PAPER_SWEEP) <= set(g)
    assert (80, 10) in g and (20, 40) in g and len(g) == len(set(g))


def test_bench_quick_json(tmp_path, capsys):
    pytest.importorskip("cvxpy")
    path = tmp_path / "bench.json"
    rc = main(
        [
            "bench",
            "--quick",
            "--threads",
            "1",
            "--n-os",
            "1",
            "--n-cs",
            "2",
            "--trials",
            "2",
            "--solves",
            "6",
            "--quiet",
            "--json",
            str(path),
        ]
    )
    assert rc == 0
    cap = capsys.readouterr()
    assert "bench:" not in cap.err
    assert "speed-up" in cap.out and "cvxpy" in cap.out
    r = json.loads(path.read_text())
    for k in (
        "scope_trial_s",
        "reference_trial_s",
        "speedup",
        "nnls_per_s",
        "batched_trials_per_s",
        "threads",
        "torch_version",
        "cpu_model",
    ):
        assert k in r, k
    assert r["threads"] == 1 and r["speedup"] > 0
    from scope_torch import fast

    fast_keys = {"fast.cone_fit"} if fast.enabled() else set()
    assert set(r["nnls_per_s"]) == {"cone_nnls_from_frame", "nnls"} | fast_keys
    assert set(r["nnls_per_s"]["nnls"]) == {"float32", "float64"}
    assert r["reference"]["solves_per_trial"] == 1 * 10 * 2 * 2 * 20
    agree = r["reference"]["agreement"]
    assert agree["within_1e-3"] == agree["n"] == 6
    assert r["scaling"]["n_opp"]["values"] == [5, 10, 20]


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
@pytest.mark.parametrize("cmd", [["bench", "--quick"], ["eval", "ablation", "--trials", "1"]])
def test_device_cuda_clear_error_on_cpu(cmd, capsys):
    assert main([*cmd, "--device", "cuda"]) == 2
    assert "CUDA not available" in capsys.readouterr().err


def test_missing_checkpoint_is_an_argparse_error(capsys):
    with pytest.raises(SystemExit) as e:
        main(["eval", "prior", "--trials", "1"])
    assert e.value.code == 2
    assert "--checkpoint" in capsys.readouterr().err


def test_truth_protocols_place_the_grasps():
    """--truth nominal (the paper's protocol) puts the tool at its nominal grasp in every trial
    and the poker within its mounting calibration; --truth box spreads them over the box."""
    box = common.sample_events(3, 5, "wrench", "poker", quiet=True, truth="box")
    nom = common.sample_events(3, 5, "wrench", "poker", quiet=True, truth="nominal")
    for ev, expect_at_nominal in ((nom, True), (box, False)):
        for k, tol in (("tool", 1e-12), ("poker", 0.003)):
            T_nom = torch.as_tensor(getattr(ev, k).object.T_ee_obj_nominal).to(torch.float64)
            off = (ev.truth.T_ee_obj[k][:, :3, 3] - T_nom[:3, 3]).norm(dim=-1)
            if expect_at_nominal:
                assert float(off.max()) < tol, (k, off)
            elif k == "tool":
                assert float(off.min()) > 1e-3
    with pytest.raises(ValueError, match="truth"):
        common.sample_events(1, 0, "wrench", "poker", quiet=True, truth="centre")


# ------------------------------------------------------------------------------ the registry
def _sub(parser, *path):
    """The sub-parser at ``path`` (``("eval", "ablation")``) of an argparse parser."""
    for name in path:
        act = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
        parser = act.choices[name]
    return parser


def _options(parser):
    return {o for a in parser._actions for o in a.option_strings} - {"-h", "--help"}


def test_registry_builds_every_command():
    p = build_parser()
    for name, mod in experiments.EVAL.items():
        m = experiments.load(mod)
        assert callable(m.run) and callable(m.format) and callable(m.add_parser), name
        assert _sub(p, "eval", name).prog == f"scope-torch eval {name}"
    for name in ("info", "demo", "train-prior", "bench", "estimate"):
        _sub(p, name)
    assert set(experiments.EVAL) >= {"cpfgrasp", "ablation", "sweep", "cpf", "refine", "prior"}


OWN = {
    "cpfgrasp": {"--object", "--n-clp", "--n-cs", "--plot", "--device"},
    "ablation": {"--truth", "--n-os", "--n-cs", "--n-clp", "--n-opp", "--tool", "--poker"}
    | {"--plot", "--device"},
    "sweep": {"--extended", "--truth", "--n-clp", "--n-opp", "--n-os", "--n-cs", "--plot"}
    | {"--device", "--tool", "--poker"},
    "cpf": {"--measurement", "--noise-process"},
    "refine": {"--repeats", "--n-os", "--n-cs", "--n-clp", "--n-opp", "--tool", "--poker"},
    "prior": {"--checkpoint", "--n-opp", "--n-os", "--n-cs", "--n-clp", "--eta-prior"}
    | {"--tool", "--poker"},
}
COMMON = {"--trials", "--seed", "--json", "--quiet", "--threads", "--ray", "--chunk"}
FOREIGN = {
    "cpfgrasp": ["--measurement", "window"],
    "ablation": ["--extended"],
    "sweep": ["--object", "hex_key"],
    "cpf": ["--n-opp", "4"],
    "refine": ["--truth", "nominal"],
    "prior": ["--checkpoint", "x.pt", "--measurement", "series"],
}


@pytest.mark.parametrize("name", sorted(OWN))
def test_each_experiment_lists_only_its_own_options(name, capsys):
    p = build_parser()
    assert _options(_sub(p, "eval", name)) == OWN[name] | COMMON
    with pytest.raises(SystemExit) as e:
        main(["eval", name, "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert f"scope-torch eval {name}" in text and "--seed" in text
    with pytest.raises(SystemExit) as e:  # an option of another experiment is an error
        main(["eval", name, *FOREIGN[name]])
    assert e.value.code == 2
    assert "unrecognized arguments" in capsys.readouterr().err


def test_help_shows_defaults_and_object_choices(capsys):
    with pytest.raises(SystemExit):
        main(["eval", "cpfgrasp", "--help"])
    text = capsys.readouterr().out
    assert "(default: hex_key)" in text and "{hex_key,poker,wrench}" in text
    assert "(default: 10)" in text  # --trials
    with pytest.raises(SystemExit) as e:
        main(["eval", "cpfgrasp", "--object", "hammer"])
    assert e.value.code == 2 and "invalid choice: 'hammer'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["eval", "sweep", "--n-clp", "10,x"])
    assert e.value.code == 2 and "--n-clp" in capsys.readouterr().err


def test_building_the_parser_imports_no_plotting_or_solver():
    code = (
        "import sys; from scope_torch.cli import build_parser; build_parser(); "
        "print(sorted(m for m in ('matplotlib', 'cvxpy') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_a_command_imports_only_its_own_experiment_and_demo_help_no_torch():
    """``main`` registers only the command its arguments name: ``demo --help`` imports neither
    torch nor trimesh, ``eval touches --help`` no other experiment; ``--help`` lists them all."""
    code = (
        "import json, sys\nfrom scope_torch.cli import main\n"
        "def run(*argv):\n"
        "    try:\n        main(list(argv))\n"
        "    except SystemExit as e:\n        print('<<MARK>>exit', e.code)\n"
        "run('demo', '--help')\n"
        "print('<<MARK>>loaded', json.dumps(['torch' in sys.modules,"
        " 'trimesh' in sys.modules]))\n"
        "run('eval', 'touches', '--help')\n"
        "print('<<MARK>>loaded', json.dumps(sorted(m.rsplit('.', 1)[1] for m in sys.modules"
        " if m.startswith('scope_torch.experiments.'))))\n"
        "run('--help')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    # demo's help, exit, loaded + touches' help, exit, loaded + the top help, exit
    demo, exit1, loaded1, exit2, loaded2, exit3 = out.stdout.split("<<MARK>>")
    assert [e.strip() for e in (exit1, exit2, exit3)] == ["exit 0"] * 3
    (first, touches), (second, top) = (x.split("\n", 1) for x in (loaded1, loaded2))
    assert "usage: scope-torch demo" in demo and "--touches" in demo
    assert "{hex_key,poker,wrench}" in demo and "(default: wrench)" in demo
    assert json.loads(first.split(None, 1)[1]) == [False, False]
    assert "usage: scope-torch eval touches" in touches and "--seed" in touches
    mods = set(json.loads(second.split(None, 1)[1]))
    assert "touches" in mods and not {"cpfgrasp", "ablation", "sweep", "refine", "bench"} & mods
    for name in ("info", "demo", "eval", "train-prior", "bench", "estimate"):  # all listed
        assert f"    {name}" in top, name


def test_demo_prints_its_first_line_before_torch_is_imported(tmp_path):
    """The first line of ``scope-torch demo`` comes before torch's import: a finder that stops
    the process at ``import torch`` sees the demo's line already printed."""
    code = (
        "import sys\n"
        "class Stop:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'torch':\n"
        "            print('torch imported', flush=True)\n"
        "            raise SystemExit(0)\n"
        "sys.meta_path.insert(0, Stop())\n"
        f"sys.argv = ['scope-torch', 'demo', '--out', {str(tmp_path)!r}, '--touches', '2']\n"
        "from scope_torch.cli import main\nmain()\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    lines = out.stdout.splitlines()
    assert lines[0].startswith("SCOPE demo: up to 2 touches, tool=wrench, poker=poker, seed=0")
    assert lines[1:] == ["torch imported"]


def test_demo_runs_touches_and_writes_figures(tmp_path, capsys):
    """Planned touches until the stop rule (a threshold every posterior meets: the demo stops
    after touch 2, the first whose spread is a posterior's), the figures, and result.json's
    records checked against themselves: each touch's errors recomputed from its recorded
    estimate and the truth, and touch 2's target on the tool surface where touch 1's recorded
    estimate places it (the belief it was planned from)."""
    from scipy.spatial.transform import Rotation

    from scope_torch.objects import load_object

    argv = ["demo", "--out", str(tmp_path), "--touches", "3", "--stop-sd", "1000,1000"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "touch 1: the standard first poke" in out and "touch 2: planned " in out
    assert "touch 3" not in out and "stop: the tool's posterior sd is within 1000 mm" in out
    assert out.count("E_agg") >= 2
    for f in ("touches.png", "convergence.png"):
        assert (tmp_path / f).read_bytes()[:4] == b"\x89PNG"
    doc = json.loads((tmp_path / "result.json").read_text())
    assert set(doc) == {"experiment", "seed", "options", "truth", "touches", "stop", "figures"} | {
        "result"
    }
    assert doc["seed"] == 0 and doc["stop"] == {"after": 2, "reason": "spread"}
    o = doc["options"]
    assert (o["touches"], o["planner"], o["stop_sd"], o["tool"]) == (
        3,
        "belief",
        [1000, 1000],
        "wrench",
    )
    recs = doc["touches"]
    assert [r["k"] for r in recs] == [1, 2]
    # only a posterior's spread stops: touch 1's is the filter's kept pairs
    assert [(r["spread"]["source"], r["done"]) for r in recs] == [
        ("kept pairs", False),
        ("posterior", True),
    ]
    assert [(r["poke"]["source"], r["poke"]["candidate"] is None) for r in recs] == [
        ("first", True),
        ("planned", False),
    ]
    assert 0 <= recs[1]["poke"]["candidate"] < recs[1]["poke"]["candidates"] == 24
    assert 0.0 <= recs[1]["poke"]["p_hit"] <= 1.0
    truth = {k: np.array(v["T_ee_obj"]) for k, v in doc["truth"].items()}
    for r in recs:
        p = r["poke"]
        assert p["part"] in {"tip", "shaft"}
        assert abs(np.linalg.norm(p["direction_ee"]) - 1.0) < 1e-9
        assert p["standoff"] > 0 and p["travel"] > 0
        assert isinstance(r["miss"], bool) and (r["errors"]["contact_mm"] is None) == r["miss"]
        assert r["errors"]["e_agg"] >= 0
        for k in ("poker", "tool"):
            assert all(v >= 0 for v in r["spread"][k].values())
            # the recorded errors follow from the recorded estimate and truth (in-plane
            # translation, geodesic rotation; float32 rounding of the poses: ~1e-6)
            T = np.array(r["estimate"][k]["T_ee_obj"])
            dp = T[:3, 3] - truth[k][:3, 3]
            assert abs(100 * np.hypot(dp[0], dp[2]) - r["errors"][k]["trans_cm"]) < 1e-3
            ang = np.degrees(Rotation.from_matrix(T[:3, :3].T @ truth[k][:3, :3]).magnitude())
            assert abs(ang - r["errors"][k]["rot_deg"]) < 1e-3
    # touch 2 was planned from touch 1's belief: its target lies on the tool's surface there
    tool = load_object("wrench")
    T1 = torch.tensor(recs[0]["estimate"]["tool"]["T_ee_obj"], dtype=torch.float64)
    t_e = torch.tensor(recs[1]["poke"]["target_ee"], dtype=torch.float64)
    x_o = torch.linalg.solve(T1, torch.cat((t_e, t_e.new_ones(1))))[:3]
    d, _ = tool.sdf(x_o[None].to(tool.surface_points.dtype), compute_grad=False)
    assert abs(float(d[0])) < tool.sdf_error_bound + 1e-4


def test_demo_stop_sd_must_be_two_numbers(capsys):
    with pytest.raises(SystemExit) as e:
        main(["demo", "--stop-sd", "2"])
    assert e.value.code == 2
    assert "argument --stop-sd: must be MM,DEG" in capsys.readouterr().err


# ------------------------------------------------------------------------------ CLI counts
@pytest.mark.parametrize(
    "argv,option",
    [
        (["eval", "ablation", "--trials", "0"], "--trials"),
        (["eval", "cpfgrasp", "--trials", "-3"], "--trials"),
        (["eval", "sweep", "--n-os", "0"], "--n-os"),
        (["train-prior", "--out", "x.pt", "--events", "0"], "--events"),
        (["bench", "--repeats", "0"], "--repeats"),
        (["eval", "ablation", "--threads", "0"], "--threads"),
    ],
)
def test_cli_counts_below_one_name_the_option(argv, option, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {option}: must be an integer >= 1" in err
