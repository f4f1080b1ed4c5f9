r"""The feasibility LP behind :func:`~sysid.control.time_bound`, solved through its dual so
that the solver's basis is as small as the input and every solve warm-starts from the last.

The primal asks for commands x ∈ [−1, 1]^m with A x ≤ b over R ≫ m rows (one per plant,
output and sample). A simplex method on it carries a basis of dimension R; its dual

    minimise  bᵀy + 1ᵀp + 1ᵀq   over y ∈ ℝ^R, p, q ∈ ℝ^m, all ≥ 0,
    subject to Aᵀy + p − q = 0  and  1ᵀy + 1ᵀp + 1ᵀq ≤ 1

has m + 1 rows. By LP duality its optimum is −s*, where s* = min_x max(max(A x − b),
max(|x| − 1), 0) is the least worst violation of the primal; the equality rows' duals are a
minimiser x (up to a sign, settled by evaluating both). A primal row that is inactive (a
band row before the settling index) is a dual column bounded to 0; a primal row added by
constraint generation is a new dual column, which leaves the current basis feasible, so
HiGHS continues from it instead of starting over.
"""

from __future__ import annotations

import numpy as np

from ..errors import ShapingError

FEASIBILITY_TOLERANCE = 1e-7
"""Largest row violation (in units of the normalised rows, O(1)) a solution may keep: HiGHS's
own primal feasibility tolerance."""


class FeasibilityLp:
    """The rows ``coefficients`` (R, m) · x ≤ ``limits`` (R,) with |x| ≤ 1, of which those
    ``chosen`` (R,) are in the model at first. A row marked ``switchable`` (R,) is active
    only from its ``sample`` (R,) on: :meth:`solve` (K) drops those with sample < K and
    answers by constraint generation, the rows it adds kept for the next solve."""

    def __init__(self, coefficients: np.ndarray, limits: np.ndarray, chosen: np.ndarray,
                 switchable: np.ndarray, sample: np.ndarray):
        import highspy

        self._inf = highspy.kHighsInf
        self._optimal = highspy.HighsModelStatus.kOptimal
        self.a, self.b = np.ascontiguousarray(coefficients, float), np.asarray(limits, float)
        self.switchable, self.sample = switchable, sample
        rows, m = self.a.shape
        self.m = m
        h = self.highs = highspy.Highs()
        h.setOptionValue("output_flag", False)
        h.setOptionValue("presolve", "off")
        empty_i, empty_v = np.zeros(0, np.int32), np.zeros(0)
        h.addRows(m, np.zeros(m), np.zeros(m), 0, np.zeros(m, np.int32), empty_i, empty_v)
        h.addRows(1, np.array([-self._inf]), np.array([1.0]), 0, np.zeros(1, np.int32),
                  empty_i, empty_v)
        equality = np.arange(m, dtype=np.int32)
        for sign in (1.0, -1.0):  # p and q: the box |x| ≤ 1
            index = np.stack([equality, np.full(m, m, np.int32)], 1).ravel()
            value = np.stack([np.full(m, sign), np.ones(m)], 1).ravel()
            h.addCols(m, np.ones(m), np.zeros(m), np.full(m, self._inf), 2 * m,
                      2 * equality, index, value)
        self.column = np.full(rows, -1)
        self.columns = 2 * m
        self.settle: int | None = None
        self.solves = 0
        self._add(np.flatnonzero(chosen))

    def _upper(self, which: np.ndarray) -> np.ndarray:
        """The dual columns' upper bounds: 0 for rows the current settling index switches
        off, unbounded otherwise."""
        off = self.switchable[which] & (self.sample[which] < (self.settle or 0))
        return np.where(off, 0.0, self._inf)

    def _add(self, which: np.ndarray) -> None:
        if which.size == 0:
            return
        n, m = which.size, self.m
        value = np.concatenate([self.a[which], np.ones((n, 1))], 1).ravel()
        index = np.tile(np.arange(m + 1, dtype=np.int32), n)
        starts = ((m + 1) * np.arange(n)).astype(np.int32)
        self.highs.addCols(n, self.b[which], np.zeros(n), self._upper(which), n * (m + 1),
                           starts, index, value)
        self.column[which] = np.arange(self.columns, self.columns + n)
        self.columns += n

    def _run(self) -> None:
        self.solves += 1
        self.highs.run()
        if self.highs.getModelStatus() != self._optimal:  # retry from scratch, by ipm
            self.highs.clearSolver()
            self.highs.setOptionValue("solver", "ipm")
            self.highs.run()
            self.highs.setOptionValue("solver", "choose")
            status = self.highs.getModelStatus()
            if status != self._optimal:
                raise ShapingError(f"time_bound: HiGHS stopped without an answer at K = "
                                   f"{self.settle} ({self.highs.modelStatusToString(status)})")

    def solve(self, settle: int) -> np.ndarray | None:
        """Commands x (m,) meeting every row active at settling index ``settle`` within
        :data:`FEASIBILITY_TOLERANCE`, or None when none exists."""
        self.settle = settle
        present = np.flatnonzero(self.column >= 0)
        self.highs.changeColsBounds(present.size, self.column[present].astype(np.int32),
                                    np.zeros(present.size), self._upper(present))
        active = ~(self.switchable & (self.sample < settle))
        while True:
            self._run()
            dual = np.asarray(self.highs.getSolution().row_dual)[:self.m]
            in_model = active & (self.column >= 0)
            x = min((dual, -dual), key=lambda v: self._violation(v, in_model))
            if self._violation(x, in_model) > FEASIBILITY_TOLERANCE:
                return None  # the least worst violation of the rows in the model is > 0
            violated = active & (self.column < 0) & (self.a @ x - self.b
                                                      > FEASIBILITY_TOLERANCE)
            if not violated.any():
                return x
            self._add(np.flatnonzero(violated))

    def _violation(self, x: np.ndarray, rows: np.ndarray) -> float:
        excess = self.a[rows] @ x - self.b[rows]
        return max(float(np.max(excess, initial=0.0)), float(np.max(np.abs(x))) - 1.0)
