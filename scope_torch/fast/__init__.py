"""The fast path: fused C++ kernels for the contact particle filter's hot loop.

Eager PyTorch spends most of a SCOPE trial on per-op overhead: a CPFGrasp step is ~25 small
tensor ops, and a trial runs 300 of them. :mod:`scope_torch.fast` compiles (once per machine,
on first use) a small C++ extension that runs *every* filter step of every (pose hypothesis,
object) row in one call, with the particles' QP costs memoised per (row, surface sample), and
a friction-cone fit kernel for the many small problems of the loop (no autograd); and
(``csrc/ik_kernels.cpp``) the damped-least-squares IK iterations of every row of a batch
(``dls_ik``, used by :mod:`scope_torch.robot.ik`; the touch rig's and the samplers' IK).

* ``available()`` -- the kernels could be built and loaded (a C++ compiler, ninja and Python's
  headers are needed; ``scripts/setup.sh`` and ``.ci/run`` install them). Where they are not,
  every caller uses the eager path, which gives the same decisions (tested).
* ``enabled()`` -- available and not switched off: ``SCOPE_TORCH_FAST=0`` in the environment,
  or ``use_fast(False)`` (also a context manager), selects the eager path everywhere.
* The build goes to ``$SCOPE_TORCH_CACHE/ext/scope_torch_fast_<key>/``, one directory per
  environment: the key hashes everything that makes a build incompatible (the source and its
  path, torch's
  version, git version, C++ ABI and install path, Python's version, ``sys.prefix`` and
  executable, the compiler and the flags; :func:`build_key`), so two virtual environments on
  one machine keep their own builds instead of rebuilding each other's. The first build
  says so on stderr (its time and a cached load's: docs/results.md, "Measurements behind the
  code's choices"). ``build_info()`` reports the directory, how long the load took and why it
  failed, if it did.

The kernels run on CPU tensors of float32 or float64 with a diagonal wrench weight; other
inputs (CUDA, a full Sigma_m, gradients needed) go through the eager path. In float64 the
kernels make the eager path's decisions (the same particles kept: tested on fixed seeds); in
float32 a resampling pick that falls within float32 rounding of a cdf step can go the other
way (rarely: docs/results.md, "Measurements behind the code's choices"), as it can between two
float32 eager runs whose sums are ordered differently.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import sys
import sysconfig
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
    "build_key",
    "kernels",
    "kernel_threads",
    "set_kernel_threads",
    "call",
]

_SRC = Path(__file__).with_name("csrc") / "cpf_kernels.cpp"
_SOURCES = (_SRC, _SRC.with_name("ik_kernels.cpp"))
_state: dict[str, Any] = {
    "module": None,
    "tried": False,
    "error": None,
    "load_s": None,
    "cached": None,
    "build_dir": None,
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


_CFLAGS = ("-O3", "-ffp-contract=off", "-fopenmp", "-std=c++17")
_LDFLAGS = ("-fopenmp",)


def _real(path: str | None) -> str:
    return os.path.realpath(path) if path else ""


def _compiler() -> dict[str, Any]:
    """The C++ compiler ``torch.utils.cpp_extension`` will call (``$CXX``, else ``c++``):
    its resolved path and that file's size and mtime (an upgrade in place changes them),
    without running it."""
    cxx = os.environ.get("CXX", "c++")
    exe = shutil.which(cxx.split()[0]) if cxx.strip() else None
    info: dict[str, Any] = {"cxx": cxx, "path": _real(exe)}
    if exe:
        st = os.stat(exe)
        info["size"], info["mtime_ns"] = st.st_size, st.st_mtime_ns
    return info


def build_key(
    cflags: tuple[str, ...] | list[str] = _CFLAGS, ldflags: tuple[str, ...] | list[str] = _LDFLAGS
) -> tuple[str, dict[str, Any]]:
    """``(key, parts)``: the hash that names the build directory, and what it hashes.

    A build is reused only by a process that could have produced it: the same kernel source
    at the same path (a second checkout builds its own), the same torch (version, git version,
    C++11 ABI, install path), the same Python (version, ABI tag, ``sys.prefix``, the
    executable's real path) and the same compiler and flags (``cflags``, ``ldflags`` and
    ``$CFLAGS`` / ``$CXXFLAGS`` / ``$LDFLAGS``). Cheap: nothing is run."""
    import torch

    parts: dict[str, Any] = {
        "source_sha256": hashlib.sha256(b"".join(p.read_bytes() for p in _SOURCES)).hexdigest(),
        # the sources' location: torch's build file names them, and ninja rebuilds a directory
        # whose build file changed (two checkouts sharing one venv would rebuild each other's)
        "source_paths": [_real(str(p)) for p in _SOURCES],
        "torch": {
            "version": str(torch.__version__),
            "git_version": str(getattr(torch.version, "git_version", "")),
            "cxx11_abi": bool(getattr(torch._C, "_GLIBCXX_USE_CXX11_ABI", False)),
            "path": _real(os.path.dirname(torch.__file__)),
        },
        "python": {
            "version": sys.version,
            "cache_tag": sys.implementation.cache_tag,
            "soabi": sysconfig.get_config_var("SOABI"),
            "prefix": _real(sys.prefix),
            "executable": _real(sys.executable),
        },
        "compiler": _compiler(),
        "flags": {
            "cflags": list(cflags),
            "ldflags": list(ldflags),
            "env": {k: os.environ.get(k, "") for k in ("CFLAGS", "CXXFLAGS", "LDFLAGS")},
        },
    }
    blob = json.dumps(parts, sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest(), parts


def _build_dir(key: str) -> Path:
    return cache_dir() / "ext" / f"scope_torch_fast_{key[:16]}"


def _build() -> Any:
    from torch.utils import cpp_extension

    if shutil.which("ninja") is None:  # the PyPI ninja's binary, when .venv/bin is not on PATH
        try:
            import ninja

            os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + os.environ.get("PATH", "")
        except ImportError:
            pass

    key, parts = build_key()
    build = _build_dir(key)
    name = build.name
    _state["build_dir"] = str(build)
    build.mkdir(parents=True, exist_ok=True)
    _state["cached"] = (build / f"{name}.so").exists()
    if not _state["cached"]:
        print(
            f"scope_torch.fast: building the C++ kernels (once per environment, ~30 s) in {build}",
            file=sys.stderr,
            flush=True,
        )
        (build / "key.json").write_text(json.dumps(parts, indent=1, sort_keys=True) + "\n")
    return cpp_extension.load(
        name=name,
        sources=[str(p) for p in _SOURCES],
        extra_cflags=list(_CFLAGS),
        extra_ldflags=list(_LDFLAGS),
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

    The rule, from measurements on 1 and 2 cores (docs/results.md, "Speed"): a kernel's rows
    (pose hypotheses x objects) are independent, so it scales with cores, while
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
    False, a load of the cached build when True; ``build_dir`` this environment's build
    directory (see :func:`build_key`)."""
    ok = available()
    return {
        "available": ok,
        "enabled": enabled(),
        "load_s": _state["load_s"],
        "cached": _state.get("cached"),
        "build_dir": _state.get("build_dir"),
        "error": _state["error"],
        "source": str(_SRC),
    }


def cone_fit(
    R: Any, p: Any, cone: Any, w: Any, weight: Any, *, check: bool = True
) -> tuple[Any, Any]:
    """The friction-cone fit of :func:`scope_torch.cone.cone_nnls_from_frame` for a shared cone
    and a diagonal weight, in the fused kernel: ``(force (..., 3), cost (...))``, no ``alpha``,
    no autograd, CPU float32/float64. The same closed-form candidates, without the refinement
    step and the certificate (the kernel is what CPFGrasp's hot loop uses; agreement with the
    eager solver is tested). ``R (..., 3, 3)``, ``p (..., 3)``, ``w (..., 6)``, ``weight
    (..., 6)`` broadcast; ``cone`` a :class:`~scope_torch.cone.FrictionCone`. ``check``:
    refuse NaN/inf values and non-positive weights (shapes and dtypes are always checked).

    Raises RuntimeError where the kernels are unavailable (see :func:`available`)."""
    import torch

    from ..cone import FrictionCone

    if not isinstance(cone, FrictionCone):
        raise TypeError(f"cone must be a scope_torch.cone.FrictionCone, got {type(cone).__name__}")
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
