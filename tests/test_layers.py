"""The house's layers: every import between scope_torch modules (module level and inside
functions, relative imports resolved), read with ``ast``; no cycle, nothing imports upward."""

from __future__ import annotations

import ast
from pathlib import Path

import scope_torch

ROOT = Path(scope_torch.__file__).resolve().parent

#: the bottom layers: they import nothing from the estimators, experiments or cli
BOTTOM = (
    "fast",
    "geometry",
    "nnls",
    "resample",
    "particle_filter",
    "devices",
    "events",
    "objects",
    "robot",
    "losses",
    "cpf",
    "cpf_robot",
    "grasp",
    "observer",
    "pose_prior",
    "pose_search",
    "io",
)
ESTIMATORS = ("scope", "refine", "priors", "active", "filters")
TOP = ("experiments", "cli", "evaluate", "bench")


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


def _in(m: str, names: tuple[str, ...]) -> bool:
    rel = m.split(".", 1)[1] if "." in m else ""
    return any(rel == n or rel.startswith(n + ".") for n in names)


def test_the_scan_sees_function_level_and_relative_imports():
    g = import_graph()
    assert "scope_torch.experiments.common" in g["scope_torch.experiments.ablation"]
    assert "scope_torch.geometry" in g["scope_torch.scope"]
    assert "scope_torch.sim" in g["scope_torch.experiments.common"]  # inside sample_events


def test_no_cycle_through_the_experiments_or_the_cli():
    for comp in cycles(import_graph()):
        assert not any(_in(m, TOP) for m in comp), comp


def test_no_import_cycle():
    assert cycles(import_graph()) == []


def test_nothing_imports_upward():
    bad = []
    for m, deps in import_graph().items():
        for d in deps:
            if _in(m, BOTTOM) and _in(d, (*ESTIMATORS, *TOP)):
                bad.append(f"{m} -> {d}")
            elif _in(m, ESTIMATORS) and _in(d, TOP):
                bad.append(f"{m} -> {d}")
            elif not _in(m, TOP) and m != "scope_torch" and _in(d, TOP):
                bad.append(f"{m} -> {d}")
    assert bad == []
