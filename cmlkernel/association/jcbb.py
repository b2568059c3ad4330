"""Joint compatibility branch and bound (JCBB; Neira & Tardos 2001; paper 001, section 4).

The interpretation tree has one level per measurement; at each level the measurement is
paired with one of its individually compatible features or with nothing (the star
branch). JCBB searches it depth first for the hypothesis with the most pairings, and
among those the lowest joint NIS, where *every* node's hypothesis -- all its pairings
together, with the cross-covariances between them -- passes the joint chi-square test.
The joint NIS of a child extends its parent's by one block of the Cholesky factor of the
joint innovation covariance (:class:`JointCompatibility`), so a node costs O(M k) for a
hypothesis of stacked size M.

Bounds: a branch is cut when even pairing every remaining measurement (that has any
individually compatible candidate) cannot reach more pairings than the best hypothesis,
or can only equal it while its joint NIS -- which never decreases along a branch -- is
already no lower.

Budgets: the search dives first along each measurement's nearest jointly compatible
candidate, which reaches the SCNN hypothesis after at most one node per measurement and
one failed test per candidate; from then on it stops after ``node_budget`` nodes or
``time_budget`` seconds of CPU time and returns, by ``fallback``, the best hypothesis found so far
(``best``, at least as good as SCNN) or the SCNN hypothesis (``scnn``); the result's
``budget_hit`` and ``fallback`` say so.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from cmlkernel.association.base import FallbackPolicy, Hypothesis
from cmlkernel.association.compatibility import JointCompatibility, hypothesis_from
from cmlkernel.association.nn import GatedAssociator, sequential_compatibility

#: the time budget is checked once every this many nodes
TIME_CHECK_NODES = 16


class _BudgetExhausted(Exception):
    """Unwinds the recursion when a budget runs out (internal)."""


class Jcbb(GatedAssociator):
    """Joint compatibility branch and bound over the individually compatible pairs.

    Args:
        config: gate probability (individual and joint tests), budgets, fallback, view
            pre-filter and the unique-feature rule (:class:`AssociationConfig`).
    """

    def solve(self, jc: JointCompatibility) -> Hypothesis:
        """Branch and bound over the pairings of ``jc``, with the budget fallback (see the
        module docstring)."""
        cfg = self.config
        res = self.search(jc)
        if not res.budget_hit:
            return hypothesis_from(jc.compat, jc, res.pairings, res.nodes)
        if cfg.fallback is FallbackPolicy.SCNN:
            hyp, tests = sequential_compatibility(jc, res.levels, cfg.unique_features)
            return hypothesis_from(jc.compat, jc, hyp, res.nodes + tests, True, cfg.fallback.value)
        return hypothesis_from(jc.compat, jc, res.pairings, res.nodes, True, cfg.fallback.value)

    def search(self, jc: JointCompatibility) -> SearchResult:
        """The interpretation-tree search alone: the best hypothesis (pairing indices of
        ``jc``) found within the budgets."""
        cfg = self.config
        compat = jc.compat
        # only measurements with some individually compatible feature make tree levels
        levels = [i for i in range(len(compat.measurements)) if compat.gate[i].any()]
        options = [[jc.index[(i, j)] for j in compat.candidates(i)] for i in levels]
        feature_of = [j for _, j in jc.pairs]
        T = len(levels)
        remaining = list(range(T, -1, -1))  # levels left from level t (inclusive)
        used = np.zeros(len(compat.features), dtype=bool)
        unique = cfg.unique_features
        best_hyp: list[int] = []
        best_n = 0
        best_nis = 0.0
        nodes = 0
        visits = 0
        node_budget = cfg.node_budget
        # CPU time of this thread, so that how far the search goes does not depend on the
        # load of the machine; read every TIME_CHECK_NODES visits (a system call)
        deadline = time.thread_time() + cfg.time_budget
        dived = False  # the budgets apply once the first dive (the SCNN hypothesis) is done
        jc.reset()

        def visit(t: int) -> None:
            nonlocal best_hyp, best_n, best_nis, nodes, visits, dived
            nodes += 1
            visits += 1
            if dived and (nodes > node_budget or (visits % TIME_CHECK_NODES == 0
                                                  and time.thread_time() > deadline)):
                raise _BudgetExhausted
            n = jc.depth
            if n > best_n or (n == best_n and jc.nis < best_nis):
                best_hyp, best_n, best_nis = jc.hypothesis, n, jc.nis
            if t == T:
                dived = True
                return
            # bound: the remaining levels can at best all be paired
            reach = n + remaining[t]
            if reach < best_n or (reach == best_n and jc.nis >= best_nis):
                return
            for q in options[t]:
                j = feature_of[q]
                if unique and used[j]:
                    continue
                if jc.push(q):  # the joint chi-square test of the whole hypothesis
                    used[j] = True
                    visit(t + 1)
                    used[j] = False
                    jc.pop()
                else:
                    nodes += 1
            # star branch: this measurement paired with nothing
            if n + remaining[t + 1] >= best_n:
                visit(t + 1)

        budget_hit = False
        if T:
            try:
                visit(0)
            except _BudgetExhausted:
                budget_hit = True
        return SearchResult(best_hyp, best_nis, nodes, budget_hit, levels)


@dataclass(frozen=True)
class SearchResult:
    """Outcome of :meth:`Jcbb.search`: the best hypothesis as pairing indices of the
    :class:`JointCompatibility`, its joint NIS, the nodes visited, whether a budget stopped
    the search, and the measurements that made tree levels (in order)."""

    pairings: list[int]
    nis: float
    nodes: int
    budget_hit: bool
    levels: list[int]
