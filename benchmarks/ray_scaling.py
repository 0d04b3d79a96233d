"""What Ray buys and costs here: ``evaluate`` on 1 and 2 Ray workers, and one sweep trial through Ray Tune
against the same trial run bare, all in this process on this machine.

* **evaluate**: the same suite run single-process (the baseline), then as Ray tasks with 1 and with 2 in
  flight on a local Ray of 2 CPUs (started once; its start-up time is printed on its own, and the
  workers are warmed by a small suite first). Speed-up = time on 1 worker / time on 2 (target ≥ 1.7).
  The tables must be equal row for row.
* **per-trial overhead**: one trial (train + evaluate, :func:`khepera_lab.rl.sweep.run_trial`) run bare in a
  fresh Python process (what running ``train`` and then ``evaluate`` by hand costs: an interpreter, its
  imports, the work), then a one-trial sweep of the same settings through Ray Tune (``run_sweep``, Ray
  already started). Overhead = (sweep wall time - bare wall time) / bare wall time (target ≤ 10 %); the
  difference in seconds is Ray's fixed cost per trial, so the share shrinks as the budget grows.

Run: ``.venv/bin/python benchmarks/ray_scaling.py`` (needs the ``sweep`` extra); figures are printed and
written to ``benchmarks/results/ray_scaling.json``. Ray runs locally on 127.0.0.1 without a dashboard.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from khepera_lab.experiments.distributed import run_suite_on_ray, start_ray, stop_ray
from khepera_lab.experiments.evaluation import run_row, run_suite
from khepera_lab.experiments.layouts import SuiteConfig
from khepera_lab.rl.sweep import SweepSpec, run_sweep, run_trial

SETS = ("villela", "ddpg")
MODES = (False, True)


def _timed(function, *args, **kwargs):
    start = time.perf_counter()
    result = function(*args, **kwargs)
    return result, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--layouts", type=int, default=16, help="layouts of the evaluate suite (default 16)")
    parser.add_argument("--steps", type=int, default=12000, help="training steps of the trial (default 12000)")
    parser.add_argument("--trial-layouts", type=int, default=4, help="layouts each trial is evaluated on")
    parser.add_argument("--part", choices=("evaluate", "trial", "both"), default="both", help="what to measure")
    args = parser.parse_args()
    out = Path(__file__).resolve().parent / "results" / "ray_scaling.json"
    results: dict[str, object] = json.loads(out.read_text()) if out.is_file() else {}
    if args.part in ("evaluate", "both"):
        results["evaluate"] = _evaluate(args.layouts)
    if args.part in ("trial", "both"):
        results["trial"] = _trial(args.steps, args.trial_layouts)
    stop_ray()
    out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {out}")


def _evaluate(layouts: int) -> dict[str, object]:
    config = SuiteConfig(seed=2025, layouts=layouts)
    single, single_s = _timed(run_suite, config, SETS, MODES)
    _, ray_start_s = _timed(start_ray, None, 2)
    run_suite_on_ray(SuiteConfig(seed=7, layouts=2), SETS, MODES, workers=2)  # warm both workers
    one, one_s = _timed(run_suite_on_ray, config, SETS, MODES, workers=1)
    two, two_s = _timed(run_suite_on_ray, config, SETS, MODES, workers=2)
    same = [run_row(r) for r in single] == [run_row(r) for r in one] == [run_row(r) for r in two]
    stop_ray()
    figures = {
        "runs": len(single),
        "single_process_s": round(single_s, 2),
        "ray_start_s": round(ray_start_s, 2),
        "ray_1_worker_s": round(one_s, 2),
        "ray_2_workers_s": round(two_s, 2),
        "speedup_2_over_1": round(one_s / two_s, 3),
        "speedup_2_over_single_process": round(single_s / two_s, 3),
        "tables_equal": same,
    }
    print(
        f"evaluate, {len(single)} runs: single process {single_s:.1f} s; Ray start {ray_start_s:.1f} s; "
        f"1 worker {one_s:.1f} s; 2 workers {two_s:.1f} s -> speed-up {one_s / two_s:.2f}x over 1 worker "
        f"(target >= 1.7), {single_s / two_s:.2f}x over the single process; tables equal: {same}"
    )
    return figures


def _trial(steps: int, trial_layouts: int) -> dict[str, object]:

    spec = SweepSpec.model_validate(
        {
            "name": "overhead",
            "steps": steps,
            "seeds": [11],
            "parameters": {"task.distance_weight": [10.0]},
            "fixed": {"task.validate_every": 0},
            "evaluation": {"layouts": trial_layouts, "modes": ["on"]},
            "eval_episodes": 10,
        }
    )
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        script = (
            "import sys; from pathlib import Path; from khepera_lab.rl.sweep import SweepSpec, run_trial; "
            f"run_trial(SweepSpec.model_validate_json({spec.model_dump_json()!r}), "
            "{'task.distance_weight': 10.0}, 11, Path(sys.argv[1]))"
        )
        _, bare_s = _timed(subprocess.run, [sys.executable, "-c", script, str(root / "bare")], check=True)
        bare = run_trial(spec, {"task.distance_weight": 10.0}, 11, root / "bare")  # reads the saved row
        start_ray(None, 2)
        rows, sweep_s = _timed(run_sweep, spec, root / "sweep", workers=1)
    overhead = (sweep_s - bare_s) / bare_s
    figures = {
        "steps": steps,
        "bare_trial_s": round(bare_s, 2),
        "bare_train_s": bare["train_s"],
        "sweep_of_one_trial_s": round(sweep_s, 2),
        "trial_inside_ray_s": rows[0]["wall_time_s"],
        "overhead": round(overhead, 4),
        "overhead_s": round(sweep_s - bare_s, 2),
        "same_score": rows[0]["score"] == bare["score"],
    }
    print(
        f"one trial ({steps} steps + {trial_layouts} layouts): bare {bare_s:.1f} s; through Ray Tune "
        f"{sweep_s:.1f} s (the trial itself {rows[0]['wall_time_s']:.1f} s inside its worker) -> overhead "
        f"{overhead:+.1%}, {sweep_s - bare_s:+.1f} s (target <= 10 %); same score: {rows[0]['score'] == bare['score']}"
    )
    return figures


if __name__ == "__main__":
    main()
