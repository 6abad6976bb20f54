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
inputs (CUDA, a full Sigma_m, gradients needed) go through the eager path. In float64 the
kernels make the eager path's decisions (the same particles kept: tested on fixed seeds); in
float32 a resampling pick that falls within float32 rounding of a cdf step can go the other
way (measured: 3 of 3000 filter rows), as it can between two float32 eager runs whose sums are
ordered differently.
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

__all__ = [
    "available",
    "enabled",
    "use_fast",
    "build_info",
    "kernels",
    "kernel_threads",
    "set_kernel_threads",
    "call",
]

_SRC = Path(__file__).with_name("csrc") / "cpf_kernels.cpp"
_state: dict[str, Any] = {
    "module": None,
    "tried": False,
    "error": None,
    "load_s": None,
    "cached": None,
}
_override: list[bool | None] = [None]
_threads: list[int | None] = [None]


def _env_on() -> bool:
    return os.environ.get("SCOPE_TORCH_FAST", "1").strip().lower() not in (
        "0",
        "false",
        "no",
        "off",
    )


def _build() -> Any:
    import shutil

    import torch
    from torch.utils import cpp_extension

    if shutil.which("ninja") is None:  # the PyPI ninja's binary, when .venv/bin is not on PATH
        try:
            import ninja

            os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + os.environ.get("PATH", "")
        except ImportError:
            pass

    src = _SRC.read_bytes()
    flags = ["-O3", "-ffp-contract=off", "-fopenmp", "-std=c++17"]
    key = hashlib.sha256(src + torch.__version__.encode() + " ".join(flags).encode()).hexdigest()
    name = f"scope_torch_fast_{key[:12]}"
    build = cache_dir() / "ext" / name
    build.mkdir(parents=True, exist_ok=True)
    _state["cached"] = (build / f"{name}.so").exists()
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
            lines = str(exc).strip().splitlines()
            _state["error"] = f"{type(exc).__name__}: {lines[-1] if lines else '(no message)'}"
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


def kernel_threads() -> int:
    """Threads the kernels run on: :func:`set_kernel_threads`, else ``$SCOPE_TORCH_KERNEL_THREADS``,
    else every core this process may use (``os.sched_getaffinity``, capped by
    ``$OMP_NUM_THREADS`` when set).

    The rule, from measurements on 1 and 2 cores (docs/results.md): a kernel's rows (pose
    hypotheses x objects) are independent, so it scales with cores (1.9x on 2 cores), while
    the eager ops around it are small and run fastest on one thread (``ScopeConfig.num_threads``
    keeps its default 1); each kernel call switches to this count and back."""
    if _threads[0] is not None:
        return _threads[0]
    env = os.environ.get("SCOPE_TORCH_KERNEL_THREADS")
    if env:
        try:
            n = int(env)
        except ValueError:
            raise ValueError(
                f"SCOPE_TORCH_KERNEL_THREADS must be a positive integer, got {env!r}"
            ) from None
        if n < 1:
            raise ValueError(f"SCOPE_TORCH_KERNEL_THREADS must be a positive integer, got {env!r}")
        return n
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n = os.cpu_count() or 1
    omp = os.environ.get("OMP_NUM_THREADS", "")
    if omp.isdigit() and int(omp) > 0:
        n = min(n, int(omp))
    return max(1, n)


def set_kernel_threads(n: int | None) -> None:
    """Set the kernels' thread count for this process (``None``: back to the default rule)."""
    if n is not None and (not isinstance(n, int) or n < 1):
        raise ValueError(f"set_kernel_threads needs a positive integer or None, got {n!r}")
    _threads[0] = n


def call(name: str, *args: Any) -> Any:
    """Run kernel ``name`` at :func:`kernel_threads` threads (torch's count is restored)."""
    import torch

    fn = getattr(kernels(), name)
    n, before = kernel_threads(), torch.get_num_threads()
    if n == before:
        return fn(*args)
    torch.set_num_threads(n)
    try:
        return fn(*args)
    finally:
        torch.set_num_threads(before)


def build_info() -> dict[str, Any]:
    """``{"available", "enabled", "load_s", "cached", "error", "source", "build_dir"}``
    (builds on first call): ``load_s`` is the first call's cost, a compile when ``cached`` is
    False, a load of the cached build when True."""
    ok = available()
    return {
        "available": ok,
        "enabled": enabled(),
        "load_s": _state["load_s"],
        "cached": _state.get("cached"),
        "build_dir": str(cache_dir() / "ext"),
        "error": _state["error"],
        "source": str(_SRC),
    }


def cone_fit(
    R: Any, p: Any, cone: Any, w: Any, weight: Any, *, check: bool = True
) -> tuple[Any, Any]:
    """The friction-cone fit of :func:`scope_torch.nnls.cone_nnls_from_frame` for a shared cone
    and a diagonal weight, in the fused kernel: ``(force (..., 3), cost (...))``, no ``alpha``,
    no autograd, CPU float32/float64. The same closed-form candidates, without the refinement
    step and the certificate (the kernel is what CPFGrasp's hot loop uses; agreement with the
    eager solver is tested). ``R (..., 3, 3)``, ``p (..., 3)``, ``w (..., 6)``, ``weight
    (..., 6)`` broadcast; ``cone`` a :class:`~scope_torch.nnls.FrictionCone`. ``check``:
    refuse NaN/inf values and non-positive weights (shapes and dtypes are always checked).

    Raises RuntimeError where the kernels are unavailable (see :func:`available`)."""
    import torch

    from ..nnls import FrictionCone

    if not isinstance(cone, FrictionCone):
        raise TypeError(f"cone must be a scope_torch.nnls.FrictionCone, got {type(cone).__name__}")
    ts = {"R": R, "p": p, "w": w, "weight": weight}
    for k, t in ts.items():
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{k} must be a torch.Tensor, got {type(t).__name__}")
        if t.device.type != "cpu" or t.dtype not in (torch.float32, torch.float64):
            raise ValueError(
                f"{k} must be a CPU float32/float64 tensor, got {t.dtype} on {t.device}"
            )
        if t.dtype != R.dtype:
            raise ValueError(f"{k} has dtype {t.dtype} but R has {R.dtype}; use one dtype")
    for k, tail in (("R", (3, 3)), ("p", (3,)), ("w", (6,)), ("weight", (6,))):
        if tuple(ts[k].shape[-len(tail) :]) != tail or ts[k].dim() < len(tail):
            raise ValueError(
                f"{k} must have shape (..., {', '.join(map(str, tail))}), got {tuple(ts[k].shape)}"
            )
    if check:  # values (one reduction per tensor; check=False in hot loops, as in nnls)
        for k, t in ts.items():
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"{k} contains NaN or inf")
        if not bool((weight > 0).all()):
            raise ValueError("weight must be positive (the diagonal of Sigma_m^-1)")
    try:
        batch = torch.broadcast_shapes(R.shape[:-2], p.shape[:-1], w.shape[:-1], weight.shape[:-1])
    except RuntimeError as exc:
        raise ValueError(f"batch dimensions of R, p, w, weight do not broadcast: {exc}") from None
    if not available():
        raise RuntimeError(f"scope_torch.fast kernels are unavailable: {_state['error']}")
    K = cone.consts(R.dtype)
    B = 1
    for d in batch:
        B *= d
    force, cost = call(
        "cone_fit_frames",
        R.detach().expand(*batch, 3, 3).reshape(B, 9).contiguous(),
        p.detach().expand(*batch, 3).reshape(B, 3).contiguous(),
        K["E"].contiguous(),
        K["nrm"].contiguous(),
        w.detach().expand(*batch, 6).reshape(B, 6).contiguous(),
        weight.detach().expand(*batch, 6).reshape(B, 6).contiguous(),
    )
    return force.reshape(*batch, 3), cost.reshape(batch)
