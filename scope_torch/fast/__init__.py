"""The fast path: fused C++ kernels for the contact particle filter's hot loop.

Eager PyTorch spends most of a SCOPE trial on per-op overhead: a CPFGrasp step is ~25 small
tensor ops, and a trial runs 300 of them. :mod:`scope_torch.fast` compiles (once per machine,
on first use) a small C++ extension that runs *every* filter step of every (pose hypothesis,
object) row in one call, with the particles' QP costs memoised per (row, surface sample), and
a friction-cone fit kernel for the many small problems of the loop (no autograd).

* ``available()`` -- the kernels could be built and loaded (a C++ compiler, ninja and Python's
  headers are needed; ``scripts/setup.sh`` and ``.ci/run`` install them). Where they are not,
  every caller uses the eager path, which gives the same decisions (tested).
* ``enabled()`` -- available and not switched off: ``SCOPE_TORCH_FAST=0`` in the environment,
  or ``use_fast(False)`` (also a context manager), selects the eager path everywhere.
* The build goes to ``$SCOPE_TORCH_CACHE/ext/`` (keyed by the source's hash and the torch
  version, so a change rebuilds); the first build takes ~20-60 s, a cached load ~0.1 s.
  ``build_info()`` reports how long the load took and why it failed, if it did.

The kernels run on CPU tensors of float32 or float64 with a diagonal wrench weight; other
inputs (CUDA, a full Sigma_m, gradients needed) go through the eager path.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import time
import warnings
from pathlib import Path
from typing import Any

from .._paths import cache_dir

__all__ = ["available", "enabled", "use_fast", "build_info", "kernels"]

_SRC = Path(__file__).with_name("csrc") / "cpf_kernels.cpp"
_state: dict[str, Any] = {"module": None, "tried": False, "error": None, "load_s": None}
_override: list[bool | None] = [None]


def _env_on() -> bool:
    return os.environ.get("SCOPE_TORCH_FAST", "1").strip().lower() not in ("0", "false", "no", "off")


def _build() -> Any:
    import torch
    from torch.utils import cpp_extension

    src = _SRC.read_bytes()
    flags = ["-O3", "-ffp-contract=off", "-fopenmp", "-std=c++17"]
    key = hashlib.sha256(src + torch.__version__.encode() + " ".join(flags).encode()).hexdigest()
    name = f"scope_torch_fast_{key[:12]}"
    build = cache_dir() / "ext" / name
    build.mkdir(parents=True, exist_ok=True)
    return cpp_extension.load(
        name=name,
        sources=[str(_SRC)],
        extra_cflags=flags,
        extra_ldflags=["-fopenmp"],
        build_directory=str(build),
        verbose=False,
    )


def kernels() -> Any:
    """The loaded extension module (building it on first use), or None where it cannot be."""
    if not _state["tried"]:
        _state["tried"] = True
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                _state["module"] = _build()
        except Exception as exc:  # noqa: BLE001 -- any build failure means "use eager"
            _state["error"] = f"{type(exc).__name__}: {str(exc).strip().splitlines()[-1:]}"
            warnings.warn(
                "scope_torch.fast: the C++ kernels could not be built, using the eager path "
                f"({_state['error']}); see scope_torch.fast.build_info()",
                RuntimeWarning,
                stacklevel=2,
            )
        _state["load_s"] = time.perf_counter() - t0
    return _state["module"]


def available() -> bool:
    """The kernels are built (or can be) and loaded."""
    return kernels() is not None


def enabled() -> bool:
    """The fast path is used: available, and not switched off by ``SCOPE_TORCH_FAST=0`` or
    :func:`use_fast`."""
    on = _override[0] if _override[0] is not None else _env_on()
    return bool(on) and available()


@contextlib.contextmanager
def _restore(prev: bool | None):
    try:
        yield
    finally:
        _override[0] = prev


def use_fast(on: bool | None = True):
    """Switch the fast path on or off for this process (``None``: back to the environment's
    choice). Also usable as ``with use_fast(False): ...``, restoring the previous choice."""
    prev = _override[0]
    _override[0] = None if on is None else bool(on)
    return _restore(prev)


def build_info() -> dict[str, Any]:
    """``{"available", "enabled", "load_s", "error", "source"}`` (builds on first call)."""
    ok = available()
    return {
        "available": ok,
        "enabled": enabled(),
        "load_s": _state["load_s"],
        "error": _state["error"],
        "source": str(_SRC),
    }
