"""Two solvers on one rollout: one drives it, the other solves each update again from the same warm start.

The benchmarks that compare two builds or settings of the generated gn solver on the worst case's
rollouts (``benchmarks/deadline_cut.py``, ``tolerance_tail.py``, ``reduced_start.py``) need the same
thing: a rollout driven by one solver (the *lead*, whose plans the rollout follows), and at every
update the same request solved by a second one from the same warm start, so that both see the
same sequence of problems. :class:`PairedSolver` is that solver; each update after the first (the
cold start) is handed to a callback as a :class:`PairedUpdate`, and what the callback returns (other
than ``None``) is kept in :attr:`PairedSolver.rows`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..nlp import LacResult, PlanRequest, Solver, Weights
from .worst_case import stats_reader

__all__ = ["PairedSolver", "PairedUpdate"]


@dataclass(frozen=True)
class PairedUpdate:
    """One update of a paired rollout.

    Attributes:
        request: The update's request.
        warm: The warm start both solves began from (the lead's previous plan).
        lead, other: The two results.
        lead_stats, other_stats: The ``last_stats`` fields asked for, after each solve (empty when none).
    """

    request: PlanRequest
    warm: LacResult
    lead: LacResult
    other: LacResult
    lead_stats: tuple[Any, ...]
    other_stats: tuple[Any, ...]


class PairedSolver:
    """A rollout's solver (:func:`lac_casadi.nlp.rollout`) that runs two solvers on each update.

    Args:
        lead: The solver whose plans the rollout follows.
        other: The solver that solves each update again from the lead's warm start.
        weights: The weights of every solve.
        record: Called with each update after the first; its value, unless ``None``, joins :attr:`rows`.
        stats: ``last_stats`` fields to read after each solve (both must be generated gn solvers then).
        alternate: Solve in turn lead first and other first, so that neither always runs with the
            caches the other left (for timings); False: the lead first.
        evaluate: Passed to both solves (``True``: each result carries its cost terms).

    Attributes:
        rows: What ``record`` returned, one entry per recorded update, in order.
    """

    def __init__(
        self,
        lead: Solver,
        other: Solver,
        weights: Weights,
        record: Callable[[PairedUpdate], Any],
        stats: tuple[str, ...] = (),
        alternate: bool = False,
        evaluate: bool = True,
    ) -> None:
        self.lead, self.other, self.weights, self.record = lead, other, weights, record
        self.alternate, self.evaluate = alternate, evaluate
        self._read = (stats_reader(lead.last_stats, stats), stats_reader(other.last_stats, stats)) if stats else None
        self._turn = 0
        self.rows: list[Any] = []

    def _one(self, solver: Solver, read: Callable[[], tuple[Any, ...]] | None, request, warm):
        res = solver.solve(request, self.weights, warm=warm, skip_checks=True, evaluate=self.evaluate)
        return res, (read() if read else ())

    def solve(
        self, request: PlanRequest, weights: Weights | None = None, warm: LacResult | None = None, **_: Any
    ) -> LacResult:
        read_lead, read_other = self._read or (None, None)
        self._turn += 1
        if self.alternate and self._turn % 2 == 0:
            other, other_stats = self._one(self.other, read_other, request, warm)
            lead, lead_stats = self._one(self.lead, read_lead, request, warm)
        else:
            lead, lead_stats = self._one(self.lead, read_lead, request, warm)
            other, other_stats = self._one(self.other, read_other, request, warm)
        if warm is not None:  # the first update starts cold: not recorded
            row = self.record(PairedUpdate(request, warm, lead, other, lead_stats, other_stats))
            if row is not None:
                self.rows.append(row)
        return lead
