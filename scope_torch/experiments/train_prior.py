"""Command ``scope-torch train-prior``: train the learned pose prior
(:class:`~scope_torch.priors.MDNPrior`) on simulated events and write its checkpoint.

The training events are simulated on stream ``seed``, the validation events on ``seed + 1``
(saved as .npz next to the checkpoint and reloaded from there); evaluate with ``scope-torch eval
prior`` on another seed (default 10000). JSON: the checkpoint path, losses, the validation NLL
(learned and uniform), the seed and options.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from pathlib import Path
from typing import Any

from ..priors import (
    OBJECTIVES,
    MDNConfig,
    MDNPrior,
    PriorDataset,
    UniformBoxPrior,
    evaluate_nll,
    save_prior,
    train_prior,
)
from .common import add_common, command, formatter, log, options, positive_int
from .prior import uniform_nll

__all__ = ["add_parser", "format", "run"]


def run(
    events: int = 200,
    out: str | Path = "prior.pt",
    seed: int = 0,
    epochs: int = 150,
    quiet: bool = True,
    objective: str = "nll",
    val_events: int | None = None,
    lr: float = 3e-3,
    batch_size: int = 64,
    data_dir: str | Path | None = None,
    config: MDNConfig | None = None,
    ray: str | None = None,
    chunk: int | None = None,
    tool: str = "wrench",
    poker: str = "poker",
) -> dict[str, Any]:
    """Simulate ``events`` training events (stream ``seed``) and a validation set (stream
    ``seed + 1``), train an :class:`MDNPrior`, write it to ``out``; returns a summary dict.

    ``data_dir``: where the simulated events are saved (.npz) and reloaded from (default: next
    to ``out``). Evaluate with :func:`scope_torch.experiments.prior.run` on another seed
    (default 10_000).

    ``ray`` / ``chunk``: the events are simulated in chunks of ``chunk`` events (one Ray task
    each at address ``ray``, :func:`.cluster.run_chunks`; else one after another here): the
    same events as in one batch (event i of a stream does not depend on the others), saved
    without their raw sensor series. When chunks fail, the finished events are saved, nothing
    is trained, and the result names the missing events (``chunking``).
    """
    if objective not in OBJECTIVES:
        raise ValueError(f"unknown objective {objective!r}; choose one of {OBJECTIVES}")
    t0 = time.perf_counter()
    out = Path(out)
    ddir = Path(data_dir) if data_dir is not None else out.parent
    n_val = val_events if val_events is not None else max(10, events // 5)
    tpath = ddir / f"prior_train_seed{seed}.npz"
    vpath = ddir / f"prior_val_seed{seed + 1}.npz"
    if ray is None and chunk is None:
        train = PriorDataset.from_events(_sample_chunk(0, events, seed, tool, poker), tpath)
        val = PriorDataset.from_events(_sample_chunk(0, n_val, seed + 1, tool, poker), vpath)
        chunking = None
    else:
        train, c1 = _simulate_chunked(events, seed, tpath, ray, chunk, quiet, tool, poker)
        val, c2 = _simulate_chunked(n_val, seed + 1, vpath, ray, chunk, quiet, tool, poker)
        chunking = {"chunk": c1["chunk"], "ray": ray, "train": c1, "val": c2}
        chunking["failed"] = c1["failed"] + c2["failed"]
        if chunking["failed"]:
            return {
                "checkpoint": None,
                "events": events,
                "val_events": n_val,
                "seed": int(seed),
                "data": [str(tpath), str(vpath)],
                "chunking": chunking,
            }
    log(quiet, f"simulated {events} + {n_val} events in {time.perf_counter() - t0:.1f} s")
    model = MDNPrior(config or MDNConfig(), seed=seed)

    def report(d: dict[str, Any]) -> None:
        if d["kind"] == "epoch" and (d["epoch"] % 10 == 0 or d["epoch"] == epochs - 1):
            v = d["val_loss"]
            log(
                quiet,
                f"epoch {d['epoch']:4d} loss {d['loss']:.4f}"
                + (f" val NLL {v:.4f}" if v is not None else ""),
            )

    hist = train_prior(
        model,
        train,
        epochs=epochs,
        lr=lr,
        batch_size=batch_size,
        seed=seed,
        callbacks=[report],
        objective=objective,
        val_dataset=val,
    )
    streams = train.streams + val.streams
    save_prior(model, out, extra={"objective": objective, "streams": streams, "epochs": epochs})
    res = {
        "checkpoint": str(out),
        "objective": objective,
        "events": events,
        "val_events": n_val,
        "epochs": epochs,
        "streams": streams,
        "train_loss": hist["train_loss"][-1],
        "best_epoch": hist["best_epoch"],
        "val_nll": evaluate_nll(model, val),  # of the kept (best validation) weights
        "val_nll_uniform": uniform_nll(UniformBoxPrior(), val),
        "elapsed_s": time.perf_counter() - t0,
        "seed": int(seed),
        "options": options(
            lr=lr,
            batch_size=batch_size,
            data_dir=data_dir,
            config=None if config is None else repr(config),
        ),
    }
    if chunking is not None:
        res["chunking"] = chunking
    return res


def _sample_chunk(first: int, count: int, seed: int, tool: str, poker: str) -> Any:
    """Events ``first .. first + count - 1`` of stream ``seed`` (one chunk)."""
    from .. import sim

    return sim.sample_dual_arm_events(count, seed=seed, tool=tool, poker=poker, first=first)


def _simulate_chunked(
    n: int,
    seed: int,
    path: Path,
    address: str | None,
    chunk: int | None,
    quiet: bool,
    tool: str,
    poker: str,
) -> tuple[PriorDataset, dict[str, Any]]:
    """``PriorDataset.from_events`` of ``n`` events of stream ``seed``, simulated in chunks (see
    :func:`run`) and saved to ``path``: the dataset of the finished chunks and the chunking
    record (``failed``: chunks with their events)."""
    from ..events import stack_events
    from ..io.npz import load_events, save_events
    from .cluster import DEFAULT_RAY_CHUNK, run_chunks

    chunk = chunk or (DEFAULT_RAY_CHUNK if address is not None else n)
    res = run_chunks(
        functools.partial(_sample_chunk, seed=seed, tool=tool, poker=poker),
        n,
        chunk,
        address,
        quiet,
        lambda a, k: f"events {a}-{a + k - 1} of stream {seed}",
    )
    record = {
        "chunk": int(chunk),
        "chunks": [[a, k] for a, k, _ in res.done],
        "missing_events": [i for a, k, _ in res.failed for i in range(a, a + k)],
        "failed": [
            {"first": a, "events": k, "seed": seed, "error": err} for a, k, err in res.failed
        ],
    }
    if not res.done:
        return PriorDataset.__new__(PriorDataset), record
    batches = [b for _, _, b in res.done]
    singles = []
    per_event = []
    for b in batches:
        for i in range(len(b)):
            singles.append(b[i])
            per_event.append(b.info["events"][i])
    ev = stack_events(singles)
    shared = {k: v for k, v in batches[0].info.items() if k in ("tool", "poker", "seed", "config")}
    ev.info = {**shared, "sampler": batches[0].info.get("sampler"), "n": len(singles)}
    ev.info["events"] = per_event
    path.parent.mkdir(parents=True, exist_ok=True)
    save_events(path, ev)
    ev = load_events(path, objects={"poker": ev.poker.object, "tool": ev.tool.object})
    return PriorDataset(ev, [(int(seed), len(singles))]), record


def format(res: dict[str, Any]) -> str:  # noqa: A001 - the experiments' common interface
    """One ``key: value`` line per entry of :func:`run`'s result."""
    return "\n".join(f"{k}: {v}" for k, v in res.items())


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``train-prior`` on an argparse ``subparsers``; returns its parser."""
    s = subparsers.add_parser(
        "train-prior",
        help="train the learned pose prior on simulated events",
        description=__doc__,
        formatter_class=formatter(),
    )
    s.add_argument("--events", type=positive_int, default=200, help="simulated training events")
    s.add_argument("--out", required=True, help="checkpoint path to write")
    s.add_argument("--epochs", type=positive_int, default=150, help="training epochs")
    s.add_argument(
        "--objective", choices=list(OBJECTIVES), default="nll", help="training objective"
    )
    add_common(s, trials_default=None, chunks=True)
    s.set_defaults(func=_cmd)
    return s


def _cmd(args: argparse.Namespace) -> int:
    kw = dict(
        events=args.events,
        out=args.out,
        seed=args.seed,
        epochs=args.epochs,
        quiet=args.quiet,
        objective=args.objective,
        ray=args.ray,
        chunk=args.chunk,
    )
    return command(args, sys.modules[__name__], kw, chunked=False)
