"""One contact particle filter loop for every measurement model.

Both contact particle filters of the library run the same algorithm on particles that live on a
discrete set of surface samples (particles are indices into it): score the particles with a
measurement model, normalise the log-weights, resample (low-variance), move (a random step and a
snap back to the nearest sample), score again, ``n_steps`` times. They differ only in the model:

* :class:`~scope_torch.cpf.CPFGrasp`: a contact on a grasped object, the measurement is the hand
  wrench (the contact's wrench basis through the wrench adjoint of the grasp), the samples are the
  object's contact region; the particles of several objects and any batch of pose hypotheses move
  together.
* :class:`~scope_torch.cpf_robot.RobotCPF`: a contact on the robot's links, the measurement is the
  residual joint torques (``tau = J_c^T f``), the samples are the links' surface samples.

:class:`ContactParticleFilter` owns the loop: the schedule of the steps, the resampling
(:func:`~scope_torch.resample.low_variance_resample`, the one resampler of the contact filters),
the normalisation of the log-weights (:func:`~scope_torch.resample.normalize_log_weights`) and the
per-step history. A model implements :class:`SurfaceModel`. Everything is batched over the
particle tensors' leading dimensions; the only Python loop is over the filter steps.

Schedule (``n_steps`` updates, update ``k`` scored with the model's measurement ``k``)::

    idx = initial particles (..., n_init)
    for k in range(n_steps):
        if k > 0:                      resample to n_particles   (the next resampling draw)
        if k > 0 or move_first:        move                      (the next motion draw)
        log_w = normalise(log p(measurement k | idx))
    if settle and n_steps == 1:        resample to n_particles, score again (no motion)

The two filters differ in order only: CPFGrasp moves its initial particles before the first
score (``move_first=True``); RobotCPF scores its ``n_init`` initial particles where they were
drawn (``move_first=False``) and returns ``n_particles`` resampled particles even from a single
update (``settle=True``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import torch

from .resample import low_variance_resample, normalize_log_weights

__all__ = ["ContactParticleFilter", "FilterResult", "SurfaceModel"]


@runtime_checkable
class SurfaceModel(Protocol):
    """What :class:`ContactParticleFilter` needs of a measurement / surface model.

    Particles are integer indices ``idx (..., N)`` into the model's surface samples; the leading
    dimensions are the model's batch (hypotheses, trials, objects) and never mix.

    Required:

    * ``score(idx, step) -> (cost, extras)``: the measurement cost ``(..., N)`` of every
      particle under update ``step``'s measurement (``inf`` for a fit that must never win), and
      any per-particle by-products (``extras``: forces, points, ...; returned with the last
      update's score in :attr:`FilterResult.extras`).
    * ``log_likelihood(cost) -> (..., N)``: the unnormalised log-likelihood of a cost (an
      elementwise map, e.g. ``spread * cost / qp_scale``).
    * ``move(idx, motion) -> idx``: the motion model: a step drawn from ``motion`` (one entry
      of the ``motion`` sequence given to :meth:`ContactParticleFilter.run`) and the snap to a
      sample.

    Optional:

    * ``cost_table() -> (..., R) or None``: the cost of *every* sample (a particle's cost
      depends only on its sample), with the leading dimensions of ``idx`` up to some point;
      when given, every update but the last looks costs up there instead of calling ``score``
      (``extras`` of those updates is None). The last update is always scored exactly.
    * ``record(idx, cost, log_w, extras) -> dict``: one history entry (default: indices,
      log-weights and costs).
    """

    def score(self, idx: torch.Tensor, step: int) -> tuple[torch.Tensor, Any]: ...

    def log_likelihood(self, cost: torch.Tensor) -> torch.Tensor: ...

    def move(self, idx: torch.Tensor, motion: Any) -> torch.Tensor: ...


@dataclass
class FilterResult:
    """The particles after the last update: ``indices (..., N)``, their normalised
    ``log_weights`` and exact ``costs``, the model's ``extras`` of that score, and the per-step
    ``history`` (None unless recorded)."""

    indices: torch.Tensor
    log_weights: torch.Tensor
    costs: torch.Tensor
    extras: Any
    history: list[dict[str, Any]] | None = None


@dataclass(frozen=True)
class ContactParticleFilter:
    """The contact particle filter loop (see the module docstring for the schedule).

    Attributes:
        n_particles: particles after each resampling.
        n_steps: measurement updates (each one score).
        move_first: move the initial particles before the first score (else they are scored
            where they were drawn, and the first motion follows the first resampling).
        settle: with a single update (``n_steps == 1``, so nothing was resampled), resample to
            ``n_particles`` after it and score again with the same measurement (no motion, no
            history entry): the result always has ``n_particles`` resampled particles.
        record_history: keep one entry per update (:meth:`SurfaceModel.record`).
    """

    n_particles: int
    n_steps: int
    move_first: bool = True
    settle: bool = False
    record_history: bool = False

    def __post_init__(self) -> None:
        for name in ("n_particles", "n_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(
                    f"ContactParticleFilter.{name} must be a positive integer, got {v!r}"
                )

    @property
    def n_resamples(self) -> int:
        """Resampling draws a run consumes."""
        if self.n_steps == 1:
            return 1 if self.settle else 0
        return self.n_steps - 1

    @property
    def n_moves(self) -> int:
        """Motion draws a run consumes (when it moves at all)."""
        return self.n_steps if self.move_first else self.n_steps - 1

    def run(
        self,
        model: SurfaceModel,
        idx: torch.Tensor,
        resample_u: torch.Tensor,
        motion: Any = None,
    ) -> FilterResult:
        """Filter from the initial particles ``idx (..., N0)``.

        Args:
            model: the :class:`SurfaceModel`.
            idx: initial sample indices (int64).
            resample_u: ``(K, ...)`` uniform offsets in [0, 1), one row per resampling (the
                ``i``-th resampling uses ``resample_u[i]``; ``K >= n_resamples``).
            motion: a sequence (e.g. a tensor ``(K, ...)``) whose ``j``-th entry is handed to
                ``model.move`` at the ``j``-th move (``len >= n_moves``), or None: no motion
                model (the particles only resample).
        """
        if resample_u.shape[0] < self.n_resamples:
            raise ValueError(
                f"resample_u has {resample_u.shape[0]} rows, the filter resamples "
                f"{self.n_resamples} times"
            )
        if motion is not None and len(motion) < self.n_moves:
            raise ValueError(
                f"motion has {len(motion)} entries, the filter moves {self.n_moves} times"
            )
        table_fn = getattr(model, "cost_table", None)
        table = table_fn() if table_fn is not None else None
        record = getattr(model, "record", None) or _default_record
        history: list[dict[str, Any]] | None = [] if self.record_history else None
        log_w = cost = extras = None
        last = self.n_steps - 1
        for step in range(self.n_steps):
            if step > 0:  # the step-th update's resampling is the (step - 1)-th
                idx = self._resample(idx, log_w, resample_u[step - 1])
            if motion is not None and (step > 0 or self.move_first):
                idx = model.move(idx, motion[step if self.move_first else step - 1])
            if table is not None and step != last:
                cost, extras = _lookup(table, idx), None
            else:
                cost, extras = model.score(idx, step)
            log_w = normalize_log_weights(model.log_likelihood(cost))
            if history is not None:
                history.append(record(idx, cost, log_w, extras))
        if self.settle and self.n_steps == 1:
            idx = self._resample(idx, log_w, resample_u[0])
            cost, extras = model.score(idx, last)
            log_w = normalize_log_weights(model.log_likelihood(cost))
        return FilterResult(idx, log_w, cost, extras, history)

    def _resample(self, idx: torch.Tensor, log_w: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        pick = low_variance_resample(log_w, n=self.n_particles, u=u, normalized=True)
        return torch.gather(idx, -1, pick)


def _lookup(table: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``table (*lead, R)`` at ``idx (*lead, *rest, N)``: each row's own samples."""
    lead = table.shape[:-1]
    return torch.gather(table, -1, idx.reshape(*lead, -1)).reshape(idx.shape)


def _default_record(
    idx: torch.Tensor, cost: torch.Tensor, log_w: torch.Tensor, extras: Any
) -> dict[str, torch.Tensor]:
    return {"indices": idx, "log_weights": log_w, "costs": cost}
