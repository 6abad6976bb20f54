"""``import scope_torch``: light (no torch, no submodule) and its public names resolve on first
access to the objects their modules define."""

from __future__ import annotations

import importlib
import re
import subprocess
import sys
from pathlib import Path

import pytest

import scope_torch as st

DOCS = [Path(st.__file__).resolve().parent.parent / "README.md"] + sorted(
    (Path(st.__file__).resolve().parent.parent / "docs").glob("*.md")
)


def test_import_loads_neither_torch_nor_a_submodule_until_a_name_is_used():
    code = (
        "import sys, scope_torch as st\n"
        "print('torch' in sys.modules, 'trimesh' in sys.modules,"
        " sorted(m for m in sys.modules if m.startswith('scope_torch.')))\n"
        "S = st.Scope\n"
        "print('torch' in sys.modules, S.__module__, 'scope_torch.sim' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.splitlines() == ["False False []", "True scope_torch.scope False"]


@pytest.mark.parametrize(
    "name,module",
    [
        ("Scope", "scope_torch.scope"),
        ("ScopeConfig", "scope_torch.scope"),
        ("select_touch", "scope_torch.active"),
        ("plan_touches", "scope_torch.planning"),
        ("CPFGrasp", "scope_torch.cpf"),
        ("load_events", "scope_torch.io"),
        ("load_robot", "scope_torch.robot"),
        ("ContactEvent", "scope_torch.events"),
    ],
)
def test_a_name_is_the_object_its_module_defines(name, module):
    assert getattr(st, name) is getattr(importlib.import_module(module), name)


def test_submodules_resolve_to_the_modules():
    for name in ("sim", "io", "metrics", "geometry", "stroke", "planning"):
        assert getattr(st, name) is importlib.import_module(f"scope_torch.{name}")


def test_every_public_name_resolves_and_dir_lists_it():
    listed = dir(st)
    for name in st.__all__:
        assert name in listed, name
        assert getattr(st, name) is not None, name
    assert "__version__" in listed
    ns: dict = {}
    exec("from scope_torch import *", ns)
    assert set(st.__all__) <= set(ns)


def test_every_name_the_docs_use_resolves():
    used = {n for f in DOCS for n in re.findall(r"\bst\.([A-Za-z_]\w*)", f.read_text())}
    assert {"Scope", "ScopeConfig", "sim", "plan_touches"} <= used  # the scan sees them
    assert sorted(n for n in used if not hasattr(st, n)) == []


def test_an_unknown_name_is_an_attribute_error_naming_it():
    with pytest.raises(AttributeError, match="no attribute 'Scoop'"):
        st.Scoop  # noqa: B018
    assert not hasattr(st, "__wrapped__")
