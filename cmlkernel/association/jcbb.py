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

Ambiguity: the search's best hypothesis is a hard decision even when a rival explains a
measurement almost as well -- a return of one of two cluster mates when the robot's
heading error shifts it half-way between their predictions and no other return pins the
heading. For each pairing whose measurement has another free, individually compatible
candidate, the rival hypothesis (that one pairing swapped, the rest kept) is compared by
the Gaussian likelihood of the stacked innovation, ``-2 ln p = D2_H + ln det S_H + const``;
when the rival is jointly compatible and the best is not ``ambiguity_odds`` times as
likely, the measurement is left unpaired (and held back from initializing a feature). An
EKF cannot undo a wrong pairing; leaving a return out only forgoes its information.
The rivals also exchange the features of two pairings (cluster mates whose returns swap)
and give a paired feature to a return the hypothesis leaves unpaired (a landmark next to a
mapped one, seen for the first time: the pairing is refused and neither return becomes a
feature until the data tell them apart).

Relocation: a pairing whose predicted measurement is ``relocation_ratio`` times less
certain than the sensor (a feature re-observed after a long absence) moves the robot by
up to the width of its gate; such pairings are kept only when the hypothesis holds at
least ``min_relocation_pairings`` of them, which must then agree on the pose (the joint
test). One return alone in a wide gate is as easily clutter or a neighbour.

Budgets: the search dives first along each measurement's nearest jointly compatible
candidate, which reaches the SCNN hypothesis after at most one node per measurement and
one failed test per candidate; from then on it stops after ``node_budget`` nodes or
``time_budget`` seconds of CPU time and returns, by ``fallback``, the best hypothesis found so far
(``best``, at least as good as SCNN) or the SCNN hypothesis (``scnn``); the result's
``budget_hit`` and ``fallback`` say so.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_factor, cho_solve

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
        nodes = res.nodes
        chosen = res.pairings
        fallback = None
        if res.budget_hit:
            fallback = cfg.fallback.value
            if cfg.fallback is FallbackPolicy.SCNN:
                chosen, tests = sequential_compatibility(jc, res.levels, cfg.unique_features)
                nodes += tests
        kept, dropped, contested = self.drop_ambiguous(jc, chosen)
        kept, refused = self.refuse_lone_relocations(jc, kept)
        hyp = hypothesis_from(jc.compat, jc, kept, nodes, res.budget_hit, fallback)
        if not dropped and not refused:
            return hyp
        return dataclasses.replace(
            hyp, gated=hyp.gated | frozenset(dropped) | contested | frozenset(refused),
            ambiguous=tuple(sorted(dropped)), relocation_refused=tuple(sorted(refused)))

    def refuse_lone_relocations(
        self, jc: JointCompatibility, chosen: Sequence[int]
    ) -> tuple[list[int], list[int]]:
        """Drop the relocating pairings of ``chosen`` when fewer than
        ``min_relocation_pairings`` (see :class:`AssociationConfig`): a pairing relocates
        when ``(det S / det R)^(1/2k)`` exceeds ``relocation_ratio``, with ``S`` its
        individual innovation covariance.

        Returns:
            the kept pairing indices and the measurements of the dropped ones.
        """
        cfg = self.config
        if cfg.relocation_ratio == 0.0 or cfg.min_relocation_pairings <= 1 or not chosen:
            return list(chosen), []
        limit = math.log(cfg.relocation_ratio)
        relocating = []
        for q in chosen:
            i, _ = jc.pairs[q]
            s, k = int(jc.starts[q]), int(jc.sizes[q])
            S = jc.S_all[s : s + k, s : s + k]
            R = np.asarray(jc.compat.measurements[i].R, dtype=float)
            ls, ld = np.linalg.slogdet(S)[1], np.linalg.slogdet(R)[1]
            if (ls - ld) / (2 * k) > limit:
                relocating.append(q)
        if not relocating or len(relocating) >= cfg.min_relocation_pairings:
            return list(chosen), []
        drop = set(relocating)
        return [q for q in chosen if q not in drop], [jc.pairs[q][0] for q in relocating]

    def drop_ambiguous(
        self, jc: JointCompatibility, chosen: Sequence[int]
    ) -> tuple[list[int], list[int], frozenset[int]]:
        """Split the pairing indices ``chosen`` into those kept and the measurements of
        the ambiguous ones (see the module docstring; ``ambiguity_odds``).

        Each rival is the whole hypothesis with one pairing ``(i, j)`` replaced by
        ``(i, j')`` for a candidate ``j'`` of measurement ``i`` not used by another pairing
        (with ``unique_features``), two pairings ``(i, j), (i', j')`` by ``(i, j'), (i', j)``
        (cluster mates whose returns swap), or ``(i, j)`` by ``(i', j)`` for a measurement
        ``i'`` left unpaired
        by the hypothesis that is individually compatible with ``j`` (two returns competing
        for one feature: a landmark next to a mapped one, seen for the first time); its
        joint NIS and log-determinant come from one Cholesky factorization of its stacked
        innovation covariance. All rivals are judged against the same best hypothesis.

        Returns:
            the kept pairing indices (in the order of ``chosen``), the measurement
            indices left unpaired, and the unpaired measurements of the rivals that made
            a pairing ambiguous (held back from initializing a feature).
        """
        odds = self.config.ambiguity_odds
        if odds == 0.0 or not chosen:
            return list(chosen), [], frozenset()
        margin = 2.0 * math.log(odds)
        compat = jc.compat
        used = {jc.pairs[q][1] for q in chosen}
        paired = {jc.pairs[q][0] for q in chosen}
        free = [i for i in range(len(compat.measurements)) if i not in paired]
        best = _nis_logdet(jc, chosen)
        if best is None:
            return list(chosen), [], frozenset()
        kept: list[int] = []
        dropped: list[int] = []
        contested: set[int] = set()

        def beaten(a: int, q_rival: int) -> bool:
            rival = list(chosen)
            rival[a] = q_rival
            return _beats(jc, rival, best, margin)

        for a, q in enumerate(chosen):
            i, j = jc.pairs[q]
            ambiguous = any(
                beaten(a, jc.index[(i, jj)]) for jj in compat.candidates(i)
                if jj != j and not (self.config.unique_features and jj in used))
            if not ambiguous:  # two pairings exchanging their features
                for b, qb in enumerate(chosen):
                    ib, jb = jc.pairs[qb]
                    if (b == a or not compat.gate[i, jb] or not compat.gate[ib, j]
                            or compat.measurements[ib].dim != compat.measurements[i].dim):
                        continue
                    rival = list(chosen)
                    rival[a], rival[b] = jc.index[(i, jb)], jc.index[(ib, j)]
                    if _beats(jc, rival, best, margin):
                        ambiguous = True
                        break
            if not ambiguous:
                for ii in free:
                    if compat.gate[ii, j] and compat.measurements[ii].dim == \
                            compat.measurements[i].dim and beaten(a, jc.index[(ii, j)]):
                        ambiguous = True
                        contested.add(ii)
                        break
            if ambiguous:
                dropped.append(i)
            else:
                kept.append(q)
        return kept, dropped, frozenset(contested)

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


def _beats(jc: JointCompatibility, rival: Sequence[int], best: tuple[float, float, int],
           margin: float) -> bool:
    """Whether the hypothesis ``rival`` is jointly compatible and its ``-2 ln`` likelihood
    (joint NIS plus ``ln det S``) within ``margin`` of ``best``'s."""
    alt = _nis_logdet(jc, rival)
    if alt is None or alt[0] > jc.threshold(alt[2]):
        return False
    return (alt[0] + alt[1]) - (best[0] + best[1]) < margin


def _nis_logdet(jc: JointCompatibility, hyp: Sequence[int]) -> tuple[float, float, int] | None:
    """Joint NIS, ``ln det S_H`` and stacked size of the hypothesis ``hyp`` (pairing
    indices of ``jc``), by one Cholesky factorization; ``None`` if ``S_H`` is not PD."""
    rows = jc.rows(hyp)
    try:
        c = cho_factor(jc.S_all[np.ix_(rows, rows)], lower=True, check_finite=False)
    except np.linalg.LinAlgError:
        return None
    nu = jc.nu[rows]
    nis = float(nu @ cho_solve(c, nu, check_finite=False))
    return nis, 2.0 * float(np.sum(np.log(np.diag(c[0])))), int(rows.size)
