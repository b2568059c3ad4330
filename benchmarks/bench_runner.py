"""Runner overhead: what ``cml simulate`` spends outside the filter on scoring and records.

Runs a generated world of point landmarks (:func:`sensors.sim.scale.scale_scenario`: 1 per
40 m^2, a loop path, a 15 m range-bearing sensor, known association) the way ``cml
simulate`` does: :func:`sensors.sim.run.simulate` with the run record kept, then the
summary, the trajectory files and ``record.jsonl`` (the map plot is left out: it is not
per-step work). CPU time (``time.process_time``), BLAS pinned to one thread, in one
process, split into

- ``filter``: the ``Cml.step`` calls (the runner's per-step CPU times);
- ``scoring``: the runner's CPU outside ``Cml.step`` on each step (association scoring
  against the simulation labels, pose NEES, the trace);
- ``record_in_step``: what keeping the record adds inside ``Cml.step``, the filter CPU of
  this run minus that of the same run without a record (same seed: the same steps; runs
  interleaved, the median of the pairwise differences);
- ``outputs``: the summary, the trajectory files and saving ``record.jsonl``;
- ``sensing``: everything else (simulated sensors, the event stream).

``overhead = (scoring + record_in_step + outputs) / total`` is the figure the runner is
held to (at most 10 %). Medians over ``--repeats`` runs of each part.

Run: ``.venv/bin/python benchmarks/bench_runner.py [--landmarks 1000] [--steps 1500]
[--repeats 3] [--seed 1]``
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any


def one(landmarks: int, steps: int, seed: int, record: bool) -> dict[str, float]:
    """One run; CPU seconds of each part."""
    import numpy as np

    from sensors.sim.command import write_outputs
    from sensors.sim.run import simulate
    from sensors.sim.scale import scale_scenario

    sc = scale_scenario(landmarks, "loop", seed=seed)
    c0 = time.process_time()
    res = simulate(sc, record=record, max_steps=steps)
    c1 = time.process_time()
    with tempfile.TemporaryDirectory() as tmp:
        res.summary()
        write_outputs(res, Path(tmp), plot=False)
    c2 = time.process_time()
    assert res.step_cpu_ms is not None and res.cml is not None
    tr_score = res.trace.score_cpu_s if res.trace is not None else float("nan")
    filt = float(np.sum(res.step_cpu_ms)) / 1e3
    return {"steps": float(res.step_ms.size), "total": c2 - c0, "run": c1 - c0,
            "filter": filt, "scoring": float(tr_score), "outputs": c2 - c1,
            "n": float(res.cml.state.n)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--landmarks", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args()

    import numpy as np
    from threadpoolctl import threadpool_limits

    import features  # noqa: F401  - registers the feature types

    with_rec: list[dict[str, float]] = []
    without: list[dict[str, float]] = []
    with threadpool_limits(1):
        for _ in range(args.repeats):  # interleaved, so that drift hits both alike
            with_rec.append(one(args.landmarks, args.steps, args.seed, True))
            without.append(one(args.landmarks, args.steps, args.seed, False))

    def med(rows: list[dict[str, float]], key: str) -> float:
        return float(np.median([r[key] for r in rows]))

    total = med(with_rec, "total")
    filt = med(with_rec, "filter")
    rec_in_step = max(0.0, float(np.median([a["filter"] - b["filter"]
                                            for a, b in zip(with_rec, without)])))
    scoring = med(with_rec, "scoring")
    outputs = med(with_rec, "outputs")
    sensing = total - filt - scoring - outputs
    out: dict[str, Any] = {
        "landmarks": args.landmarks, "steps": int(med(with_rec, "steps")),
        "final_n": int(med(with_rec, "n")), "repeats": args.repeats,
        "total_cpu_s": total, "filter_cpu_s": filt, "scoring_cpu_s": scoring,
        "record_in_step_cpu_s": rec_in_step, "outputs_cpu_s": outputs,
        "sensing_cpu_s": sensing,
        "overhead_fraction": (scoring + rec_in_step + outputs) / total,
    }
    for k, v in out.items():
        print(f"  {k:<22} {v:.4g}" if isinstance(v, float) else f"  {k:<22} {v}")
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
