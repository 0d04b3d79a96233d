"""Does the default DDPG recipe work for every seed? Train seeds 0..N-1, evaluate each pair on the suite.

For each seed: ``khepera-lab train follower --seed S`` then ``khepera-lab train leader --seed S --follower
<that follower>`` (the documented recipe with every other setting at its default: each role starts from
its law prior, ``khepera_lab/rl/prior.py``); then the pair runs the seeded evaluation suite
(``khepera-lab evaluate``'s layouts, both cooperation modes) beside Villela. Reported per seed and
over seeds (mean with a 95 % percentile bootstrap interval over seeds, and rliable's interquartile
mean when rliable is installed), as Henderson et al. (AAAI 2018) and Agarwal et al. (NeurIPS 2021)
ask: beats-Villela rate, median total-IAE ratio, arrivals, collisions, stalls, wheel-sign flips per
second. The seed whose figures sit at the median is named, so the shipped policy can be that one
rather than the best.

Run: ``.venv/bin/python benchmarks/seeds.py --seeds 0 1 2 3 4 --layouts 20 --out runs/seeds``
(``--jobs 2`` trainings at once, one torch thread each; about 5 minutes of CPU per seed to train, and the
evaluation; ``--workers 2`` evaluates on a local Ray). ``--evaluate-only`` re-evaluates folders
trained before. Writes ``OUT/seeds.json`` and
``OUT/seeds.md`` and, with ``--results``, ``benchmarks/results/seeds_hold_tolerance.json`` (the suite
as shipped: its reversal hysteresis and slot tolerance; ``seeds.json`` with ``--reversal-hold 0
--slot-tolerance 0``, ``seeds_hold.json`` with ``--slot-tolerance 0``, ``seeds_no_fallback*.json`` with
``--no-fallback``, a ``_straight`` suffix with ``--pass-clearance 0``).
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path

from khepera_lab.cli.suite import suite_arguments, suite_settings
from khepera_lab.experiments.evaluation import suite_record
from khepera_lab.experiments.layouts import SuiteConfig
from khepera_lab.experiments.seeds import seed_report, seed_table


def train_pair(seed: int, out: Path, extra: list[str]) -> dict[str, float]:
    """Train the follower, then the leader on it, for one seed; returns the wall time of each."""
    folder = out / f"seed{seed}"
    times = {}
    follower = folder / "follower"
    for role, args in (
        ("follower", []),
        (
            "leader",
            ["--follower", str(follower / "policy.safetensors")],
        ),
    ):
        target = folder / role
        if (target / "policy.safetensors").is_file():
            continue
        command = [sys.executable, "-m", "khepera_lab.cli", "train", role, "--seed", str(seed),
                   "--out", str(target), *args, *extra]
        started = time.perf_counter()
        folder.mkdir(parents=True, exist_ok=True)
        log = folder / f"{role}.log"  # a file, not a pipe: a training outlives this script if it is killed
        with log.open("w") as handle:
            done = subprocess.run(command, stdout=handle, stderr=subprocess.STDOUT, text=True, timeout=3600)
        if done.returncode != 0:
            raise RuntimeError(f"seed {seed} {role}: {log.read_text().strip().splitlines()[-1:]} (see {log})")
        times[role] = time.perf_counter() - started
        # Beside the run, not in it: wall time is this machine's, and the run's folder is the policy's.
        record = folder / "train_seconds.json"
        known = json.loads(record.read_text()) if record.is_file() else {}
        record.write_text(json.dumps({**known, role: round(times[role], 1)}))
    return times


def recorded_train_seconds(seed: int, out: Path) -> dict[str, float]:
    """The wall times a seed's trainings recorded (empty for folders trained before they were)."""
    record = out / f"seed{seed}" / "train_seconds.json"
    return json.loads(record.read_text()) if record.is_file() else {}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--layouts", type=int, default=20)
    parser.add_argument("--suite-seed", type=int, default=2025)
    parser.add_argument("--out", type=Path, default=Path("runs/seeds"))
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--workers", type=int, default=None,
                        help="evaluate on a local Ray with this many workers (default: in this process)")
    parser.add_argument("--evaluate-only", action="store_true")
    parser.add_argument("--train-only", action="store_true")
    parser.add_argument("--results", action="store_true",
                        help="also write benchmarks/results/seeds.json (seeds_hold.json with the hold on)")
    suite_arguments(parser)
    parser.add_argument("train_args", nargs="*", help="extra arguments for both train commands (after --)")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    train_times: dict[int, dict] = {}
    if not args.evaluate_only:
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            futures = {s: pool.submit(train_pair, s, args.out, args.train_args) for s in args.seeds}
            for s, future in futures.items():
                train_times[s] = future.result()
                print(f"seed {s}: trained {train_times[s]}", flush=True)
        if args.train_only:
            return 0
    train_times = {s: train_times.get(s) or recorded_train_seconds(s, args.out) for s in args.seeds}
    suite = SuiteConfig(layouts=args.layouts, seed=args.suite_seed, **suite_settings(args))
    folders = [args.out / f"seed{s}" for s in args.seeds]
    if args.workers is None:
        report = seed_report(folders, suite)
    else:
        from functools import partial

        from khepera_lab.experiments.distributed import run_suite_on_ray, stop_ray

        try:
            report = seed_report(folders, suite, run=partial(run_suite_on_ray, workers=args.workers))
        finally:
            stop_ray()
    table = seed_table(report)
    result = {
        "seeds": args.seeds,
        "suite": suite_record(suite),
        "per_seed": {name: {mode: asdict(s) for mode, s in modes.items()} for name, modes in report.per_seed.items()},
        "aggregate": report.aggregate,
        "median_seed": report.median_seed,
        "train_seconds": train_times,
        "machine": {"python": platform.python_version(), "processor": platform.machine()},
    }
    (args.out / "seeds.json").write_text(json.dumps(result, indent=2))
    (args.out / "seeds.md").write_text(table)
    print(table)
    if args.results:
        name = ("seeds_no_fallback" if args.no_fallback else "seeds") + ("_hold" if args.reversal_hold > 0 else "")
        name += "_tolerance" if args.slot_tolerance > 0 else ""
        name += "_route" if args.formation_frame == "route" else ""
        name += ("_straight" if args.pass_clearance == 0 else "") + ".json"
        Path(__file__).with_name("results").joinpath(name).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
