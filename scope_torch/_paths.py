"""Where the shipped robot and object descriptions live.

The repository keeps ``robots/`` and ``objects/`` at its top level (next to ``scope_torch/``);
the package is installed editable (``pip install -e .``) so they are found beside it. Set
``SCOPE_TORCH_ROBOTS`` / ``SCOPE_TORCH_OBJECTS`` to point elsewhere.
"""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def robots_dir() -> Path:
    return Path(os.environ.get("SCOPE_TORCH_ROBOTS", REPO_ROOT / "robots"))


def objects_dir() -> Path:
    return Path(os.environ.get("SCOPE_TORCH_OBJECTS", REPO_ROOT / "objects"))


def known_objects() -> list[str]:
    """Names of the objects shipped in ``objects_dir()`` (one ``<name>.json`` each)."""
    d = objects_dir()
    return sorted(p.stem for p in d.glob("*.json")) if d.is_dir() else []


def cache_dir() -> Path:
    """User cache directory for SDF grids: $SCOPE_TORCH_CACHE, else $XDG_CACHE_HOME/scope_torch."""
    env = os.environ.get("SCOPE_TORCH_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME", str(Path.home() / ".cache"))
    return Path(base) / "scope_torch"
