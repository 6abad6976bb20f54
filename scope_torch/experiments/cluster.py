"""Experiments split into chunks of trials, on Ray or one after another in this process
(``--ray [ADDRESS]``, ``--chunk N``).

A run of ``n`` trials with seed ``s`` becomes the chunks ``[a, a + c)`` of ``c = --chunk``
trials (the last one shorter); each chunk is one call of the experiment's own batched
``run`` (one Ray task with ``--ray``), and the chunks' results are merged into the JSON of one
run (the module's ``merge``, else :func:`merge_generic`). A chunk is:

- for an experiment whose ``run`` takes ``first=`` (cpfgrasp, ablation, sweep, cpf, refine,
  prior; train-prior's event generation): ``run(trials=c, seed=s, first=a)``: the trials'
  simulated inputs are those of the whole run (events ``a .. a + c - 1`` of stream ``s``), and
  the estimator's random stream is seeded with ``s + a``;
- otherwise (touches, whose trial ``b`` is the rig of seed ``s + b``): ``run(trials=c,
  seed=s + a)``, the same rigs as the whole run, the estimator's stream seeded with ``s + a``.

The estimators draw their random numbers from one generator for the whole batch, so a trial's
estimate depends on its seed and on the chunk size (which trials share its generator): the
chunk size is part of a run's definition and recorded in the JSON (``chunking``). The same
``--chunk`` gives the same per-trial results with and without ``--ray``; without ``--chunk``
and ``--ray`` nothing is chunked (one batch, today's run; a chunk of all trials is that run).
Simulated inputs (events, rigs, training events) do not depend on the chunking.

Failing chunks are retried by Ray (:data:`RETRIES` times, any exception), then named with
their trials and seeds; the finished chunks are kept and merged (``chunking["missing_trials"]``,
``chunking["failed"]``), and the command exits with status 1. Progress: one line per finished
chunk on stderr.

Test hook: ``SCOPE_TORCH_FAIL_CHUNKS="A[:K],..."`` makes the chunk that starts at trial ``A``
raise :class:`InjectedFailure` on its first ``K`` attempts (every attempt without ``:K``);
attempts are counted in files under a temporary folder of this machine (a local Ray).
"""

from __future__ import annotations

import functools
import inspect
import math
import os
import sys
import tempfile
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .args import CLIError, log, positive_int

__all__ = [
    "DEFAULT_RAY_CHUNK",
    "RETRIES",
    "ChunkedRun",
    "InjectedFailure",
    "add_chunk_options",
    "chunk_bounds",
    "chunked",
    "init_ray",
    "merge_generic",
    "pool",
    "run_chunks",
]

#: Ray retries of a failing chunk (attempts = RETRIES + 1)
RETRIES = 2
#: trials per chunk under ``--ray`` when ``--chunk`` is not given
DEFAULT_RAY_CHUNK = 10
RAY_HINT = '--ray needs the ray package: pip install -e ".[cluster]"'
FAIL_ENV = "SCOPE_TORCH_FAIL_CHUNKS"


class InjectedFailure(RuntimeError):
    """The failure that :data:`FAIL_ENV` injects into a chunk (tests)."""


class ChunkError(RuntimeError):
    """A chunk's failure that Ray retries: any exception but bad input."""


class BadInput(ValueError):
    """A chunk refused its input (ValueError, TypeError, FileNotFoundError): not retried; the
    run stops with that error (as without chunks)."""


def add_chunk_options(s: Any, what: str = "trials") -> None:
    """``--ray [ADDRESS]`` and ``--chunk N``."""
    s.add_argument(
        "--ray",
        nargs="?",
        const="local",
        default=None,
        metavar="ADDRESS",
        help=f"run the {what} in chunks as Ray tasks: no ADDRESS starts a local Ray on this "
        "machine, 'auto' or HOST:PORT joins a running cluster (`ray start --head`); needs "
        'pip install -e ".[cluster]"',
    )
    s.add_argument(
        "--chunk",
        type=positive_int,
        default=None,
        help=f"{what} per chunk (one Ray task each; without --ray the chunks run one after "
        f"another here). The per-trial results depend on the seed and the chunk size. "
        f"Default: all in one chunk without --ray, {DEFAULT_RAY_CHUNK} with --ray",
    )


def chunk_bounds(n: int, chunk: int) -> list[tuple[int, int]]:
    """``[(first, count), ...]`` covering ``0 .. n - 1`` in chunks of ``chunk``."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk must be an integer >= 1, got {chunk!r}")
    return [(a, min(chunk, n - a)) for a in range(0, n, chunk)]


def pool(parts: list[tuple[int, float, float]]) -> tuple[float, float]:
    """Mean and sample std of the union of groups given as ``(count, mean, sample std)``."""
    n = sum(k for k, _, _ in parts)
    mean = sum(k * m for k, m, _ in parts) / n
    ss = sum((k - 1) * s * s + k * (m - mean) ** 2 for k, m, s in parts)
    return mean, (math.sqrt(max(ss, 0.0) / (n - 1)) if n > 1 else 0.0)


# ------------------------------------------------------------------------------- Ray
def init_ray(address: str, quiet: bool = True) -> Any:
    """Import ray (one-line error naming the extra when missing) and connect: ``"local"``
    starts a Ray on this machine, ``"auto"`` / ``HOST:PORT`` joins a cluster. An already
    initialised Ray (e.g. a test's) is used as it is."""
    try:
        import ray
    except ImportError as e:
        raise ImportError(RAY_HINT) from e
    if not ray.is_initialized():
        kw: dict[str, Any] = {"log_to_driver": False}
        if quiet:
            kw["logging_level"] = "ERROR"
        if address == "local":
            # workers at the driver's priority (Ray's default niceness 15 starves them on a
            # machine shared with other work); RAY_worker_niceness set by the user wins
            os.environ.setdefault("RAY_worker_niceness", "0")
            ray.init(include_dashboard=False, **kw)
        else:
            ray.init(address=address, **kw)
    return ray


def _fail_spec() -> dict[int, int | None]:
    spec: dict[int, int | None] = {}
    for part in os.environ.get(FAIL_ENV, "").split(","):
        if part.strip():
            a, _, k = part.strip().partition(":")
            spec[int(a)] = int(k) if k else None
    return spec


def _call(fn: Callable[[int, int], Any], first: int, count: int, fail: Any) -> Any:
    """One chunk (in a Ray worker or here): ``fn(first, count)``; ``fail``: the test hook's
    ``(folder, attempts to fail or None)``."""
    if fail is not None:
        folder, times = fail
        Path(folder, f"{first}-{uuid.uuid4().hex}").touch()
        attempt = sum(1 for p in Path(folder).iterdir() if p.name.startswith(f"{first}-"))
        if times is None or attempt <= times:
            raise ChunkError(
                f"InjectedFailure: injected failure of the chunk at trial {first} "
                f"(attempt {attempt})"
            )
    try:
        return fn(first, count)
    except (ValueError, TypeError, FileNotFoundError) as e:
        raise BadInput(f"{e}") from e
    except Exception as e:  # noqa: BLE001 - anything else may be the machine's: retried
        raise ChunkError(f"{type(e).__name__}: {e}") from e


class ChunkedRun:
    """What :func:`run_chunks` returns: ``done`` ``[(first, count, result)]`` in trial order,
    ``failed`` ``[(first, count, error text)]``."""

    def __init__(self, done: list, failed: list) -> None:
        self.done, self.failed = done, failed


def run_chunks(
    fn: Callable[[int, int], Any],
    n: int,
    chunk: int,
    address: str | None = None,
    quiet: bool = True,
    label: Callable[[int, int], str] | None = None,
    num_cpus: float = 1,
) -> ChunkedRun:
    """``fn(first, count)`` for every chunk of ``chunk_bounds(n, chunk)``: one Ray task each
    (``address``: see :func:`init_ray`; retried :data:`RETRIES` times on any exception), or
    one after another in this process when ``address`` is None (no retries). A line per
    finished chunk on stderr unless ``quiet``. Failures do not stop the others."""
    bounds = chunk_bounds(n, chunk)
    label = label or (lambda a, k: f"trials {a}-{a + k - 1}")
    spec = _fail_spec()
    tmp = tempfile.mkdtemp(prefix="scope_torch_fail_") if spec else None
    fails = {a: ((tmp, spec[a]) if a in spec else None) for a, _ in bounds}
    done: dict[int, tuple[int, int, Any]] = {}
    failed: dict[int, tuple[int, int, str]] = {}
    t0 = time.perf_counter()

    def report(a: int, k: int, err: str | None) -> None:
        m = len(done) + len(failed)
        what = "done" if err is None else f"FAILED ({err})"
        log(
            quiet,
            f"chunk {m}/{len(bounds)} ({label(a, k)}) {what}; {time.perf_counter() - t0:.1f} s, "
            f"{len(failed)} failed",
        )

    if address is None:
        for a, k in bounds:
            try:
                done[a] = (a, k, _call(fn, a, k, fails[a]))
                report(a, k, None)
            except ChunkError as e:  # reported, the other chunks kept
                failed[a] = (a, k, str(e))
                report(a, k, failed[a][2])
    else:
        ray = init_ray(address, quiet)
        task = ray.remote(num_cpus=num_cpus, max_retries=RETRIES, retry_exceptions=[ChunkError])(
            _call
        )
        refs = {task.remote(fn, a, k, fails[a]): (a, k) for a, k in bounds}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            a, k = refs[ready[0]]
            try:
                done[a] = (a, k, ray.get(ready[0]))
                report(a, k, None)
            except Exception as e:  # noqa: BLE001 - the task's error, after Ray's retries
                cause = getattr(e, "cause", None) or e
                if isinstance(cause, BadInput):
                    for r in pending:
                        ray.cancel(r)
                    raise BadInput(str(cause)) from None
                text = str(cause).strip().splitlines()
                failed[a] = (
                    a,
                    k,
                    f"{text[-1] if text else type(cause).__name__} (after {RETRIES + 1} attempts)",
                )
                report(a, k, failed[a][2])
    return ChunkedRun([done[a] for a in sorted(done)], [failed[a] for a in sorted(failed)])


# ------------------------------------------------------------------------------ merging
_TOTALS = ("elapsed_s",)


def merge_generic(parts: list[tuple[int, Any]], lengths: bool = True) -> Any:
    """Merge the results of chunks given as ``[(trials, result)]`` into one run's:

    - ``"trials"``: summed; keys named ``per_trial`` or ending in ``_trials``, and (outside
      ``options``) lists of numbers as long as each chunk's trials: the chunks' lists
      concatenated (per-trial values);
    - keys with ``median`` in their name: None (a median over all trials does not follow from
      the chunks' medians; the per-trial values are there);
    - a float ``x`` with a sibling ``x_sem`` (standard error of a mean over trials): the pooled
      mean and standard error (:func:`pool`); ``elapsed_s``: summed; other floats: means over
      trials (means, shares, per-trial times), weighted by the chunks' trials;
    - dicts: key by key; lists of equal length: item by item; other values: the first
      chunk's (they are equal: options, names, counts).
    """
    ws = [w for w, _ in parts]
    vals = [v for _, v in parts]
    v0 = vals[0]
    if isinstance(v0, dict):
        out: dict[str, Any] = {}
        for key, x in v0.items():
            xs = [v.get(key) for v in vals]
            if key == "trials" and all(isinstance(t, int) for t in xs):
                out[key] = sum(xs)
            elif key == "per_trial" or key.endswith("_trials") or (lengths and _per_trial(xs, ws)):
                out[key] = [y for v in xs for y in (v or [])]
            elif "median" in key and isinstance(x, (int, float, type(None))):
                out[key] = None
            elif key.endswith("_sem") and key[:-4] in v0:
                continue  # pooled with its mean below
            elif f"{key}_sem" in v0 and isinstance(x, float):
                sems = [v[f"{key}_sem"] for v in vals]
                m, s = pool(
                    [(w, mu, se * math.sqrt(w)) for w, mu, se in zip(ws, xs, sems, strict=True)]
                )
                out[key], out[f"{key}_sem"] = m, s / math.sqrt(sum(ws))
            else:
                sub = lengths and key != "options"
                out[key] = merge_generic(list(zip(ws, xs, strict=True)), sub)
        return out
    if isinstance(v0, list) and all(isinstance(v, list) and len(v) == len(v0) for v in vals):
        return [merge_generic([(w, v[i]) for w, v in parts], lengths) for i in range(len(v0))]
    if isinstance(v0, float) and all(isinstance(v, (int, float)) for v in vals):
        return sum(w * float(v) for w, v in parts) / sum(ws)
    return v0


def _merge_touches(done: list[tuple[int, int, Any]]) -> Any:
    """``eval touches``: :func:`merge_generic`, then per policy the median touches to the
    threshold from the merged per-trial values, by the rule of ``touches.run_policy`` (trials
    that never reach it count as beyond the budget; None when fewer than half reach it)."""
    out = merge_generic([(k, r) for _, k, r in done])
    budget = int(out.get("touches", 0))
    for pol in out.get("policies", {}).values():
        t = pol.get("touches_to_threshold")
        if not isinstance(t, dict) or "per_trial" not in t:
            continue
        ttt, n = t["per_trial"], len(t["per_trial"])
        reached = [x for x in ttt if x is not None]
        allv = sorted(reached + [budget + 1] * (n - len(reached)))
        t["median"] = None
        if reached and 2 * len(reached) >= n:
            t["median"] = (
                float(allv[(n - 1) // 2]) if n % 2 else 0.5 * (allv[n // 2 - 1] + allv[n // 2])
            )
    return out


#: merges of experiments without a ``merge`` of their own, by module
_MERGES: dict[str, Callable[[list[tuple[int, int, Any]]], Any]] = {
    "scope_torch.experiments.touches": _merge_touches,
}


def _per_trial(xs: list[Any], ws: list[int]) -> bool:
    """Lists of numbers (or None), each as long as its chunk's trials."""
    return all(
        isinstance(v, list)
        and len(v) == w
        and all(y is None or (isinstance(y, (int, float)) and not isinstance(y, bool)) for y in v)
        for v, w in zip(xs, ws, strict=True)
    )


def _first_param(run: Callable[..., Any]) -> bool:
    return "first" in inspect.signature(run).parameters


def _chunk_call(
    run: Callable[..., Any], kw: dict[str, Any], count_key: str, first: int, count: int
) -> Any:
    """One chunk of ``run``: ``first=`` where it takes it, else the seed offset."""
    kw = dict(kw)
    kw[count_key] = count
    if _first_param(run):
        kw["first"] = first
    else:
        kw["seed"] = int(kw.get("seed", 0)) + first
    return run(**kw)


def chunked(
    run: Callable[..., Any],
    kw: dict[str, Any],
    *,
    address: str | None,
    chunk: int | None,
    quiet: bool = True,
    merge: Callable[[list[tuple[int, int, Any]]], Any] | None = None,
    count_key: str = "trials",
) -> tuple[dict[str, Any], list[tuple[int, int, str]]]:
    """``run(**kw)`` split into chunks of ``chunk`` (default :data:`DEFAULT_RAY_CHUNK` with
    Ray, else all in one) of ``kw[count_key]`` trials, on Ray at ``address`` or here; merged
    by ``merge([(first, count, result)])`` (default: :func:`merge_generic`, the seed set back to
    the run's). Returns the merged result, with ``chunking`` (the chunk size, the address, the
    finished chunks, the missing trials and the failures), and the failures."""
    n = int(kw[count_key])
    seed = int(kw.get("seed", 0))
    chunk = chunk or (DEFAULT_RAY_CHUNK if address is not None else n)
    offset = not _first_param(run)

    def label(a: int, k: int) -> str:
        seeds = f"seeds {seed + a}-{seed + a + k - 1}" if offset else f"seed {seed}"
        return f"trials {a}-{a + k - 1}, {seeds}"

    res = run_chunks(
        functools.partial(_chunk_call, run, kw, count_key), n, chunk, address, quiet, label
    )
    if res.done:
        merge = merge or _MERGES.get(getattr(run, "__module__", ""))
        if merge is not None:
            out = merge(res.done)
        else:
            out = merge_generic([(k, r) for _, k, r in res.done])
        if offset and "seed" in out:
            out["seed"] = seed
    else:
        out = {"seed": seed, count_key: 0}
    missing = [i for a, k, _ in res.failed for i in range(a, a + k)]
    out["chunking"] = {
        "chunk": int(chunk),
        "ray": address,
        "chunks": [[a, k] for a, k, _ in res.done],
        "seed_rule": "seed + first" if offset else "first",
        "missing_trials": missing,
        "failed": [
            {
                "first": a,
                "trials": k,
                "seeds": list(range(seed + a, seed + a + k)) if offset else None,
                "seed": seed,
                "error": err,
            }
            for a, k, err in res.failed
        ],
    }
    if res.failed:
        print(
            f"{len(res.failed)} of {len(res.failed) + len(res.done)} chunks failed: "
            + "; ".join(label(a, k) for a, k, _ in res.failed)
            + f"; the result holds the {n - len(missing)} finished trials and names the "
            "missing ones (chunking.missing_trials)",
            file=sys.stderr,
            flush=True,
        )
    return out, res.failed


def check_chunkable(args: Any, **refused: Any) -> None:
    """Refuse options that do not run chunked (``name=value`` set), before any work."""
    if getattr(args, "ray", None) is None and getattr(args, "chunk", None) is None:
        return
    for name, value in refused.items():
        if value not in (None, False):
            raise CLIError(
                f"--{name.replace('_', '-')} does not run with --ray / --chunk "
                "(run it without them)"
            )
