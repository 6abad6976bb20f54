"""The house's layers: every import between scope_torch modules (module level and inside
functions, relative imports resolved), read with ``ast``; no cycle, nothing imports upward."""

from __future__ import annotations

import ast
from pathlib import Path

import scope_torch

ROOT = Path(scope_torch.__file__).resolve().parent

#: The layers, bottom to top. Each module and package of scope_torch sits in exactly one; a module
#: imports only from the layers that ``MAY_IMPORT`` names for its own.
LAYERS: dict[str, tuple[str, ...]] = {
    # foundations: geometry, the solvers, data and files, the robot and objects, the contact
    # models; they import nothing from the layers above
    "bottom": (
        "_paths",
        "_tensor_checks",
        "calibration",
        "cone",
        "contact_model",
        "cpf",
        "cpf_robot",
        "cpf_tables",
        "devices",
        "events",
        "fast",
        "geometry",
        "grasp",
        "io",
        "losses",
        "nnls",
        "objects",
        "observer",
        "particle_filter",
        "point_index",
        "poke_geometry",
        "pose_prior",
        "pose_search",
        "progress",
        "resample",
        "robot",
        "stroke",
    ),
    # choosing and planning the next touch from a belief (no estimator inside)
    "planning": ("active", "planning"),
    "estimators": ("scope", "refine", "priors"),
    # the simulated rig: what a real robot does not have; it serves the evaluations
    "sim": ("sim",),
    # scoring against the truth and pictures
    "report": ("metrics", "viz"),
    "top": ("experiments", "cli"),
}
MAY_IMPORT: dict[str, set[str]] = {
    "bottom": {"bottom"},
    "planning": {"bottom", "planning"},
    "estimators": {"bottom", "planning", "estimators"},
    "sim": {"bottom", "planning", "sim"},
    "report": {"bottom", "planning", "estimators", "report"},
    "top": set(LAYERS),
}
#: the package itself (``import scope_torch as st``) re-exports the public names of every layer,
#: ``st.sim`` included; it is no layer


def _modules() -> dict[str, tuple[Path, bool]]:
    out = {}
    for f in ROOT.rglob("*.py"):
        parts = list(f.relative_to(ROOT.parent).with_suffix("").parts)
        pkg = parts[-1] == "__init__"
        out[".".join(parts[:-1] if pkg else parts)] = (f, pkg)
    return out


def import_graph() -> dict[str, set[str]]:
    """``module -> the scope_torch modules it imports`` (anywhere in the file)."""
    mods = _modules()

    def known(name: str) -> str | None:
        while name not in mods and "." in name:
            name = name.rsplit(".", 1)[0]
        return name if name in mods else None

    graph: dict[str, set[str]] = {}
    for m, (f, pkg) in mods.items():
        deps: set[str] = set()
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(node, ast.Import):
                deps.update(a.name for a in node.names if a.name.split(".")[0] == "scope_torch")
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    here = m.split(".") if pkg else m.split(".")[:-1]
                    base = ".".join(here[: len(here) - node.level + 1] + [node.module or ""])
                    base = base.rstrip(".")
                else:
                    base = node.module or ""
                if base.split(".")[0] != "scope_torch":
                    continue
                for a in node.names:  # `from . import sim` imports the module scope_torch.sim
                    sub = f"{base}.{a.name}"
                    deps.add(sub if sub in mods else base)
        graph[m] = {d for d in map(known, deps) if d is not None and d != m}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _rel(m: str) -> str:
    return m.split(".", 1)[1] if "." in m else ""


def layer_of(m: str) -> str | None:
    """The layer of module ``m`` (``scope_torch.x.y`` is in the layer that names ``x``)."""
    top = _rel(m).split(".")[0]
    hits = [name for name, members in LAYERS.items() if top in members]
    return hits[0] if len(hits) == 1 else None


def test_the_scan_sees_function_level_and_relative_imports():
    g = import_graph()
    assert "scope_torch.experiments.common" in g["scope_torch.experiments.ablation"]
    assert "scope_torch.geometry" in g["scope_torch.scope"]
    assert "scope_torch.sim" in g["scope_torch.experiments.common"]  # inside sample_events


def test_every_module_sits_in_one_existing_layer():
    top_level = {_rel(m).split(".")[0] for m in _modules() if m != "scope_torch"}
    named = [n for members in LAYERS.values() for n in members]
    assert sorted(n for n in set(named) if named.count(n) > 1) == []  # one layer each
    assert sorted(set(named) - top_level) == []  # no layer names a module that does not exist
    assert sorted(top_level - set(named)) == []  # every module and package is placed


def test_no_import_cycle():
    assert cycles(import_graph()) == []


def test_nothing_imports_upward():
    bad = []
    for m, deps in import_graph().items():
        if m == "scope_torch":
            continue
        for d in deps:
            if d != "scope_torch" and layer_of(d) not in MAY_IMPORT[layer_of(m)]:
                bad.append(f"{m} ({layer_of(m)}) -> {d} ({layer_of(d)})")
            elif d == "scope_torch" and layer_of(m) != "top":
                bad.append(f"{m} ({layer_of(m)}) -> scope_torch (the whole package)")
    assert bad == []


def test_only_the_experiments_and_the_cli_import_the_simulator():
    """A real robot estimates and plans without ``sim/``: nothing outside sim/, experiments/
    and cli imports it (the package root re-exports it as ``st.sim``)."""
    bad = [
        f"{m} -> {d}"
        for m, deps in import_graph().items()
        for d in deps
        if layer_of(d) == "sim" and m != "scope_torch" and layer_of(m) not in ("sim", "top")
    ]
    assert bad == []
