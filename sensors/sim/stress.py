"""The stress suite: world families x seeds, scored against known association and the ideal EKF.

A *family* is a scenario file whose world (and noise) the seed draws
(:mod:`sensors.sim.generator`); the suite runs every family over ``seeds`` seeds in three
filter variants, all on the same draws of each seed:

* ``family``: the family's own filter (its linearization, association, initialization);
* ``known``: the same with association by label (the reference the family's ATE is
  compared with), standard linearization;
* ``ideal``: known association with every Jacobian at the truth (Huang et al. 2010,
  section 3): an EKF that must be consistent, so its ANEES validates the harness.

A variant identical to another (a family that already uses known association) is run once.
Per family :func:`family_scores` gives the false-pairing rate, features mapped against the
landmarks the sensors saw, the ATE ratio to the known-association run of the same seed,
each run's share of steps whose robot NEES is inside the 95 % chi-square bound, the
divergences (ATE above :data:`DIVERGED_ATE_M` or NEES share below
:data:`DIVERGED_NEES_SHARE`) each with its seed, and the Monte Carlo ANEES of the
``known`` (standard EKF drift) and ``ideal`` variants with its bounds for the seed count.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cmlkernel.consistency import chi2_bound
from cmlkernel.errors import ConfigError
from cmlkernel.montecarlo import (
    ResultStore,
    SweepConfig,
    SweepResult,
    Task,
    make_tasks,
    run_sweep,
    sweep_statistics,
)
from sensors.sim.nees_command import ScenarioRun, explicit_mapping
from sensors.sim.scenario import Scenario, load_scenario
from sensors.sim.sensors import _PointSensorConfig
from sensors.sim.trajectory import Trajectory
from sensors.sim.world import World

Array = NDArray[np.float64]

#: a run diverged when its ATE exceeds this (m) ...
DIVERGED_ATE_M = 1.0
#: ... or its share of steps with robot NEES inside the 95 % bound is below this
DIVERGED_NEES_SHARE = 0.5
#: the default number of seeds per family
DEFAULT_SEEDS = 50
#: the variants a family runs, by role
ROLES = ("family", "known", "ideal")


@dataclass(frozen=True)
class Family:
    """A family: its name, scenario file and validated scenario."""

    name: str
    path: Path
    scenario: Scenario

    def variants(self) -> dict[str, str]:
        """``role -> variant name`` (:func:`sensors.sim.nees_command.parse_variant`);
        a role whose filter equals an earlier one's maps to that variant."""
        f = self.scenario.filter
        family = f"{f.linearization.value}+{f.association}"
        return {"family": family, "known": "standard+known", "ideal": "ideal+known"}


def load_families(folder: Path, names: Sequence[str] | None = None) -> list[Family]:
    """Every ``*.yaml`` family of ``folder`` in name order (or the ``names`` given), all
    validated before anything runs."""
    if not folder.is_dir():
        raise ConfigError(f"no family folder {folder}", "--scenarios")
    fams = []
    for f in sorted(folder.glob("*.yaml")):
        sc = load_scenario(f)
        fams.append(Family(sc.name or f.stem, f, sc))
    if not fams:
        raise ConfigError(f"no *.yaml family in {folder}", "--scenarios")
    if names:
        known = {f.name: f for f in fams}
        missing = [n for n in names if n not in known]
        if missing:
            raise ConfigError(f"unknown famil{'y' if len(missing) == 1 else 'ies'} "
                              f"{', '.join(missing)} (in {folder}: {', '.join(known)})",
                              "--families")
        fams = [known[n] for n in names]
    return fams


def observed_landmarks(world: World, trajectory: Trajectory, scenario: Scenario,
                       steps: int) -> int:
    """How many landmarks ``(N, 2)`` some point sensor had within its range and field of
    view at one of its sensing steps among the first ``steps`` (the sensing schedule of
    :func:`sensors.sim.run.simulate`)."""
    from cmlkernel import geometry as geo

    lm = world.landmarks
    if lm.shape[0] == 0:
        return 0
    seen = np.zeros(lm.shape[0], dtype=bool)
    dt = trajectory.dt
    for c in scenario.sensors:
        if not isinstance(c, _PointSensorConfig):
            continue
        per = max(1, int(round(1.0 / (c.rate_hz * dt))))
        ks = np.arange(per, steps + 1, per)
        poses = geo.compose(trajectory.poses[ks], np.asarray(c.mount, dtype=float))
        half = np.deg2rad(c.fov_deg) / 2
        for chunk in np.array_split(np.arange(ks.size), max(1, ks.size * lm.shape[0] // 2_000_000)):
            p = poses[chunk]
            d = lm[None, :, :] - p[:, None, :2]
            r = np.hypot(d[..., 0], d[..., 1])
            ok = (r <= c.max_range) & (r >= c.min_range)
            if c.fov_deg < 360:
                b = geo.wrap_angle(np.arctan2(d[..., 1], d[..., 0]) - p[:, None, 2])
                ok &= np.abs(b) <= half
            seen |= ok.any(axis=0)
    return int(seen.sum())


@dataclass
class StressRun(ScenarioRun):
    """The run function of the suite: :class:`ScenarioRun`'s arrays plus the map counts
    (``features_mapped``; ``features_mapped_true``, ``features_spurious`` and
    ``features_duplicate`` by the true feature each represents over the run,
    :class:`sensors.sim.run.AssociationCounts`; ``landmarks_observed``) and
    ``robot_nees_share`` (share of steps whose robot NEES is inside its 95 % bound)."""

    def __call__(self, task: Task) -> dict[str, Any]:
        res, hook = self.simulate(task)
        out = self.arrays(res, hook)
        mapped = res.association.map_counts(res.features)
        nees = res.robot_nees[1:]
        fin = nees[np.isfinite(nees)]
        out.update(
            features_mapped=len(res.features),
            features_mapped_true=mapped["mapped_true"],
            features_spurious=mapped["spurious"],
            features_duplicate=mapped["duplicate"],
            landmarks_observed=observed_landmarks(res.world, res.trajectory, res.scenario,
                                                  int(res.step_ms.size)),
            robot_nees_share=float(np.mean(fin <= chi2_bound(3, 0.95))) if fin.size
            else math.nan)
        out.update({k: float(v) for k, v in res.extra.items()
                    if isinstance(v, (int, float)) and not isinstance(v, bool)})
        return out


def run_family(family: Family, seeds: int, store_dir: Path, config: SweepConfig,
               max_steps: int | None = None) -> SweepResult:
    """The sweep of one family: ``seeds`` seeds x its distinct variants (stored in
    ``store_dir``; a rerun resumes)."""
    variants = list(dict.fromkeys(family.variants().values()))
    fp = {"scenario": explicit_mapping(family.scenario), "master_seed": family.scenario.seed,
          "max_steps": max_steps, "kind": "stress"}
    store = ResultStore(store_dir, fp)
    tasks = make_tasks(variants, seeds, family.scenario.seed)
    return run_sweep(StressRun(family.scenario, max_steps), tasks, store, config)


def _runs_by_index(result: SweepResult, variant: str) -> dict[int, tuple[int, dict[str, Any]]]:
    return {o.task.index: (o.task.seed, o.values) for o in result.successes(variant)
            if o.values is not None}


def _f(v: Any) -> float:
    return float(np.asarray(v))


def family_scores(family: Family, result: SweepResult) -> dict[str, Any]:
    """The suite's figures of one family (see the module docstring), plain data."""
    roles = family.variants()
    stats = sweep_statistics(result)
    runs = {role: _runs_by_index(result, v) for role, v in roles.items()}
    fam, ref = runs["family"], runs["known"]
    per_seed = []
    for i in sorted(fam):
        seed, r = fam[i]
        assoc = dict(zip([str(n) for n in np.asarray(r["association_names"]).tolist()],
                         np.asarray(r["association"], dtype=float).tolist(), strict=True))
        observed = _f(r["landmarks_observed"])
        ate = _f(r["ate_rmse_m"])
        ate_ref = _f(ref[i][1]["ate_rmse_m"]) if i in ref else math.nan
        share = _f(r["robot_nees_share"])
        per_seed.append({
            "index": i, "seed": seed, "ate_m": ate, "ate_known_m": ate_ref,
            "ate_ratio": ate / ate_ref if ate_ref > 0 else math.nan,
            "robot_nees_share": share,
            "features_mapped": int(_f(r["features_mapped"])),
            "features_mapped_true": int(_f(r["features_mapped_true"])),
            "features_spurious": int(_f(r["features_spurious"])),
            "features_duplicate": int(_f(r.get("features_duplicate", 0))),
            "landmarks_observed": int(observed),
            "mapped_ratio": _f(r["features_mapped"]) / observed if observed else math.nan,
            "true_pairings": int(assoc.get("true_pairings", 0)),
            "false_pairings": int(assoc.get("false_pairings", 0)),
            "duplicate_pairings": int(assoc.get("duplicate_pairings", 0)),
            "batch_pairings": int(assoc.get("batch_true_pairings", 0)
                                  + assoc.get("batch_false_pairings", 0)),
            "batch_false_pairings": int(assoc.get("batch_false_pairings", 0)),
            "diverged": bool(ate > DIVERGED_ATE_M or not share >= DIVERGED_NEES_SHARE),
        })
    divergences = []
    for role in ROLES:
        if role != "family" and roles[role] == roles["family"]:
            continue
        for i in sorted(runs[role]):
            seed, r = runs[role][i]
            ate, share = _f(r["ate_rmse_m"]), _f(r["robot_nees_share"])
            if ate > DIVERGED_ATE_M or not share >= DIVERGED_NEES_SHARE:
                divergences.append({"role": role, "variant": roles[role], "index": i,
                                    "seed": seed, "ate_m": ate, "robot_nees_share": share,
                                    "reproduce": reproduce_command(family, roles[role], seed)})
    tp = sum(p["true_pairings"] for p in per_seed)
    fp = sum(p["false_pairings"] for p in per_seed)
    ratio = np.array([p["mapped_ratio"] for p in per_seed], dtype=float)
    ate_ratio = np.array([p["ate_ratio"] for p in per_seed], dtype=float)
    shares = np.array([p["robot_nees_share"] for p in per_seed], dtype=float)

    def anees(role: str) -> dict[str, Any]:
        s = stats.get(roles[role], {}).get("summary", {})
        return {"variant": roles[role], "runs": int(s.get("runs", 0)),
                "failed": int(s.get("failed", 0)),
                "inside": s.get("robot_inside", math.nan),
                "above": s.get("robot_above", math.nan),
                "anees_mean": s.get("robot_anees_mean", math.nan),
                "ate_mean_m": s.get("ate_rmse_m_mean", math.nan),
                "final_rms_position_m": s.get("rms_position_final_m", math.nan)}

    f = family.scenario
    return {
        "family": family.name, "file": family.path.name, "variant": roles["family"],
        "landmarks": _world_size(per_seed), "seeds": len(per_seed),
        "failed": len(result.failures(roles["family"])),
        "association": f.filter.association,
        "initialization": f.filter.initialization.value,
        "pairings": tp + fp, "false_pairings": fp,
        "false_pairing_rate": fp / (tp + fp) if tp + fp else 0.0,
        "runs_with_false_pairings": int(sum(p["false_pairings"] > 0 for p in per_seed)),
        "duplicate_pairings": sum(p["duplicate_pairings"] for p in per_seed),
        "runs_with_duplicates": int(sum(p["features_duplicate"] > 0 for p in per_seed)),
        "batch_pairings": sum(p["batch_pairings"] for p in per_seed),
        "batch_false_pairings": sum(p["batch_false_pairings"] for p in per_seed),
        "mapped_ratio_min": _nanstat(np.nanmin, ratio),
        "mapped_ratio_median": _nanstat(np.nanmedian, ratio),
        "mapped_ratio_max": _nanstat(np.nanmax, ratio),
        "runs_mapped_within_5pct": _share(np.abs(ratio - 1.0) <= 0.05, ratio),
        "runs_mapped_90pct": _share(np.array([p["features_mapped_true"]
                                              >= 0.9 * p["landmarks_observed"]
                                              for p in per_seed], dtype=bool), ratio),
        "ate_median_m": _nanstat(np.nanmedian, np.array([p["ate_m"] for p in per_seed])),
        "ate_ratio_median": _nanstat(np.nanmedian, ate_ratio),
        "ate_ratio_p95": _nanstat(lambda a: np.nanpercentile(a, 95), ate_ratio),
        "runs_ate_within_1.2x": _share(ate_ratio <= 1.2, ate_ratio),
        "robot_nees_share_median": _nanstat(np.nanmedian, shares),
        "runs_nees_share_80pct": _share(shares >= 0.8, shares),
        "divergences": divergences,
        "known": anees("known"), "ideal": anees("ideal"),
        "per_seed": per_seed,
    }


def _world_size(per_seed: list[dict[str, Any]]) -> int:
    return max((p["landmarks_observed"] for p in per_seed), default=0)


def _share(mask: NDArray[np.bool_], values: Array) -> float:
    ok = np.isfinite(values)
    return float(np.mean(mask[ok])) if ok.any() else math.nan


def _nanstat(fn: Any, a: Array) -> float:
    a = np.asarray(a, dtype=float)
    return float(fn(a)) if np.isfinite(a).any() else math.nan


def reproduce_command(family: Family, variant: str, seed: int) -> str:
    """The ``cml simulate`` command that reruns one seed of a family in ``variant``."""
    lin, assoc = variant.split("+")
    f = family.scenario.filter
    note = ""
    if lin != f.linearization.value or assoc != f.association:
        note = f"  # with filter {{linearization: {lin}, association: {assoc}}}"
    return f"cml simulate {family.path} --seed {seed}{note}"


__all__ = ["DEFAULT_SEEDS", "DIVERGED_ATE_M", "DIVERGED_NEES_SHARE", "Family", "StressRun",
           "family_scores", "load_families", "observed_landmarks", "reproduce_command",
           "run_family"]
