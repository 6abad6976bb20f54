"""What the experiments share: CLI errors and option types, the ``--seed/--json/--quiet/--threads``
options (and ``--ray/--chunk``, :mod:`.cluster`), SCOPE's ``--n-os/--n-cs/--n-clp/--n-opp``
overrides, the experiment-command body (:func:`command`), the device and thread settings, JSON
output, messages on stderr, and the simulated dual-arm trials of the SCOPE evaluations
(``TRUTH_PROTOCOLS``).

Nothing here imports an experiment; every experiment may import this.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from ..devices import DeviceError
from ..devices import resolve_device as _resolve_device
from ..objects import known_objects
from .args import CLIError, formatter, log, positive_int, positive_ints

__all__ = [
    "TRUTH_PROTOCOLS",
    "CLIError",
    "add_common",
    "add_device",
    "add_objects",
    "add_scope_options",
    "add_truth",
    "command",
    "cpu",
    "figure_command",
    "formatter",
    "generator",
    "json_ready",
    "log",
    "on_device",
    "options",
    "positive_int",
    "positive_ints",
    "resolve_device",
    "sample_events",
    "set_threads",
    "write_json",
]


def resolve_device(name: str | None) -> torch.device:
    """``"cpu"`` / ``"cuda"`` / ``"cuda:N"`` -> torch.device, with a clear error when CUDA is
    not available in this torch build or on this machine (:func:`scope_torch.devices.
    resolve_device`, reported as a CLI error naming ``--device``)."""
    try:
        return _resolve_device(name, "--device")
    except DeviceError as e:
        raise CLIError(str(e)) from e


def set_threads(n: int | None) -> int:
    """Set torch's intra-op thread count when ``n`` is given; return the count in use."""
    if n is not None:
        if n < 1:
            raise CLIError(f"--threads must be >= 1, got {n}")
        torch.set_num_threads(int(n))
    return torch.get_num_threads()


def json_ready(o: Any) -> Any:
    """``json.dumps(default=)``: tensors as lists, tuples as lists, paths as strings."""
    if isinstance(o, torch.Tensor):
        return o.detach().cpu().tolist()
    if isinstance(o, tuple):
        return list(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_json(path: str | Path | None, obj: Any) -> None:
    """Write ``obj`` as indented JSON to ``path`` (its folder made); nothing when ``path`` is
    None or empty."""
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(obj, indent=1, default=json_ready))


def options(**kw: Any) -> dict[str, Any]:
    """The options of a run as JSON-ready values (what every result records)."""
    out = {}
    for k, v in kw.items():
        if isinstance(v, (tuple, list)):
            v = [list(x) if isinstance(x, tuple) else x for x in v]
        elif isinstance(v, (Path, torch.device)):
            v = str(v)
        out[k] = v
    return out


def generator(seed: int) -> torch.Generator:
    """A CPU generator seeded with ``seed``."""
    return torch.Generator().manual_seed(int(seed))


def cpu(x: Any) -> Any:
    """Tensors (inside dicts too) detached on the CPU."""
    if isinstance(x, torch.Tensor):
        return x.detach().cpu()
    if isinstance(x, dict):
        return {k: cpu(v) for k, v in x.items()}
    return x


def on_device(fn: Callable[[], Any], device: Any) -> Any:
    """Run ``fn()``; on a non-CPU device, turn a device mismatch inside the library into a
    clear error naming what blocks it."""
    if device is None or torch.device(device).type == "cpu":
        return fn()
    try:
        return fn()
    except (RuntimeError, ValueError) as e:
        raise CLIError(
            f"the estimator does not run on {device} yet: {type(e).__name__}: {e} "
            "(random draws use a CPU torch.Generator without device=, and tensors made inside "
            "scope.py/cpf.py default to the CPU; see docs/results.md, 'GPU')"
        ) from e


#: ``truth=`` of the SCOPE evaluations: where the simulator puts the true in-hand poses.
#: "box": uniform in the prior box (every trial a different grasp; the default, the harder and
#: more general test); "nominal": the nominal grasp in every trial, as in the paper, whose ground
#: truth was one calibrated crosshair grasp with the prior box centred on it (the poker keeps
#: its mounting-calibration error). The random initialisation is the same in both.
TRUTH_PROTOCOLS = {
    "box": {},
    "nominal": {"tool_spread": (0.0, 0.0, 0.0), "poker_spread": (0.0, 0.0, 0.0)},
}


def sample_events(
    trials: int,
    seed: int,
    tool: str = "wrench",
    poker: str = "poker",
    quiet: bool = True,
    device: Any = None,
    truth: str = "box",
    first: int = 0,
) -> Any:
    """``trials`` simulated dual-arm events (stream ``seed``, events ``first ..``) under the
    truth protocol ``truth`` (see ``TRUTH_PROTOCOLS``), moved to ``device`` when it is not the
    CPU."""
    from .. import sim

    if truth not in TRUTH_PROTOCOLS:
        raise ValueError(f"truth must be one of {sorted(TRUTH_PROTOCOLS)}, got {truth!r}")
    t0 = time.perf_counter()
    ev = sim.sample_dual_arm_events(
        trials, seed=seed, tool=tool, poker=poker, first=first, **TRUTH_PROTOCOLS[truth]
    )
    log(quiet, f"sampled {trials} events in {time.perf_counter() - t0:.1f} s")
    if device is not None and torch.device(device).type != "cpu":
        ev = ev.to(device=device)
    return ev


# ------------------------------------------------------------------------------ options
def add_common(
    s: argparse.ArgumentParser,
    seed_default: int = 0,
    trials_default: int | None = 10,
    chunks: bool | None = None,
) -> None:
    """``--trials`` (unless ``trials_default`` is None), ``--seed``, ``--json``, ``--quiet``,
    ``--threads``; ``--ray`` and ``--chunk`` (:mod:`.cluster`) when ``chunks`` (default: when
    there is ``--trials``)."""
    if trials_default is not None:
        s.add_argument(
            "--trials", type=positive_int, default=trials_default, help="simulated trials"
        )
    s.add_argument("--seed", type=int, default=seed_default, help="random seed")
    s.add_argument("--json", default=None, help="write the result to this JSON file")
    s.add_argument("--quiet", action="store_true", help="no progress bar or messages on stderr")
    s.add_argument(
        "--threads",
        type=positive_int,
        default=None,
        help="torch intra-op threads (default: torch's default)",
    )
    if chunks if chunks is not None else trials_default is not None:
        from .cluster import add_chunk_options

        add_chunk_options(s, "trials" if trials_default is not None else "events")


#: SCOPE's overrides on the command line: option -> help
_SCOPE_OPTIONS = {
    "n_os": "override N_os (iterations)",
    "n_cs": "override N_cs (CPFGrasp steps)",
    "n_clp": "override N_clp (contact particles)",
    "n_opp": "override N_opp (pose particles)",
}


def add_scope_options(s: argparse.ArgumentParser, *names: str) -> None:
    """``--n-os``, ``--n-cs``, ``--n-clp``, ``--n-opp`` (those in ``names``; all when none is
    named): ScopeConfig overrides, default None (the config's own)."""
    for name in names or tuple(_SCOPE_OPTIONS):
        s.add_argument(
            f"--{name.replace('_', '-')}",
            type=positive_int,
            default=None,
            help=_SCOPE_OPTIONS[name],
        )


def command(
    args: argparse.Namespace,
    module: Any,
    kw: dict[str, Any],
    count_key: str = "trials",
    chunked: bool = True,
) -> int:
    """The experiment commands' body: threads (``--threads``), ``module.run(**kw)`` (chunked,
    on Ray with ``--ray``, when ``--ray`` or ``--chunk`` is given and ``chunked``:
    :func:`.cluster.chunked`, merged by ``module.merge`` where it has one), ``module.format``
    on stdout, the JSON (``--json``). Exit status 0, or 1 when chunks failed (the result holds
    the finished ones and names the missing, ``chunking``)."""
    set_threads(getattr(args, "threads", None))
    failed: list = []
    address, chunk = getattr(args, "ray", None), getattr(args, "chunk", None)
    if not chunked or (address is None and chunk is None):
        res = module.run(**kw)
        failed = list(res.get("chunking", {}).get("failed") or [])
    else:
        from .cluster import chunked

        res, failed = chunked(
            module.run,
            kw,
            address=address,
            chunk=chunk,
            quiet=bool(getattr(args, "quiet", False)),
            merge=getattr(module, "merge", None),
            count_key=count_key,
        )
    if not failed or res.get("chunking", {}).get("chunks"):
        print(module.format(res))
    write_json(getattr(args, "json", None), res)
    return 1 if failed else 0


def figure_command(
    args: argparse.Namespace, module: Any, names: tuple[str, ...] = (), **kw: Any
) -> int:
    """:func:`command` for an experiment that draws figures (``--plot``, which chunks cannot
    write): ``module.run`` gets ``trials``, ``seed``, ``plot_dir`` and ``device`` from the common
    options, the options ``names`` under their own names, and ``kw``."""
    from .cluster import check_chunkable

    check_chunkable(args, plot=args.plot)
    kw = dict(
        trials=args.trials,
        seed=args.seed,
        **{n: getattr(args, n) for n in names},
        **kw,
        plot_dir=args.plot,
        device=resolve_device(args.device),
    )
    return command(args, module, kw)


def add_truth(s: argparse.ArgumentParser) -> None:
    """``--truth``: one of ``TRUTH_PROTOCOLS``."""
    s.add_argument(
        "--truth",
        choices=sorted(TRUTH_PROTOCOLS),
        default="box",
        help="true in-hand poses uniform in the prior box, or the nominal grasp in every trial "
        "(the paper's protocol)",
    )


def add_device(s: argparse.ArgumentParser) -> None:
    """``--device``."""
    s.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")


def add_objects(s: argparse.ArgumentParser, tool: str = "wrench", poker: str = "poker") -> None:
    """``--tool`` and ``--poker``: object names shipped in objects/."""
    names = known_objects()
    s.add_argument("--tool", choices=names, default=tool, help="the tool arm's held object")
    s.add_argument("--poker", choices=names, default=poker, help="the poking arm's held object")
