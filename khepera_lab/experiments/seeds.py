"""Learning results as the field reports them: one trained pair per seed, figures per seed and over seeds.

A training seed is one draw of a random process; a recipe's result is the distribution of its seeds'
results (Henderson et al., "Deep RL that Matters", AAAI 2018; Agarwal et al., "Deep RL at the Edge of the
Statistical Precipice", NeurIPS 2021). :func:`seed_set` turns a seed's folder (``follower/`` and
``leader/`` policy folders as ``khepera-lab train`` writes them) into a controller set; :func:`seed_report`
runs the suite for each seed beside a baseline and aggregates: the mean over seeds with a 95 % percentile
bootstrap interval, rliable's interquartile mean when rliable is installed, and the seed whose figure is
the median (the one to ship, rather than the best).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from khepera_lab.controllers.sets import ControllerSet, ddpg_leader
from khepera_lab.experiments.evaluation import LayoutRun, SetSummary, run_suite, summarise
from khepera_lab.experiments.layouts import SuiteConfig
from khepera_lab.experiments.tables import markdown_table
from khepera_lab.model.scenario import DDPGControllerConfig

FIGURES = (
    "beats_baseline",
    "median_total_iae_ratio",
    "arrivals",
    "successes",
    "collisions",
    "stalls",
    "follower_stalls",
    "max_flips_per_s",
)
"""The per-seed figures aggregated over seeds (fields of :class:`SetSummary`)."""


def seed_set(folder: Path, name: str | None = None) -> ControllerSet:
    """The DDPG controller set of one trained seed: ``folder/follower`` drives the followers (and a
    non-cooperative leader), ``folder/leader`` the cooperative leader. Either may be missing, in which
    case the shipped one is used."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"--seeds: {folder} is not a folder")
    follower = folder / "follower" / "policy.safetensors"
    leader = folder / "leader" / "policy.safetensors"
    if not follower.is_file() and not leader.is_file():
        raise FileNotFoundError(f"--seeds: {folder} holds neither follower/ nor leader/policy.safetensors")
    follower_name = str(follower) if follower.is_file() else "follower"
    return ControllerSet(
        name=name or f"ddpg_{folder.name}",
        leader=ddpg_leader(follower_name, str(leader) if leader.is_file() else "leader"),
        follower=DDPGControllerConfig(policy=follower_name, cooperative_policy=None),
    )


def bootstrap_mean(values: Sequence[float], samples: int = 10_000, seed: int = 0) -> tuple[float, float, float]:
    """The mean of ``values`` and its 95 % percentile bootstrap interval (resampling the seeds)."""
    data = np.asarray(values, dtype=float)
    rng = np.random.default_rng(seed)
    means = rng.choice(data, size=(samples, data.size), replace=True).mean(axis=1)
    return float(data.mean()), float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def interquartile_mean(values: Sequence[float]) -> float | None:
    """rliable's interquartile mean of the per-seed values (None when rliable is not installed)."""
    try:
        from rliable import metrics
    except ImportError:
        return None
    return float(metrics.aggregate_iqm(np.asarray(values, dtype=float)[:, None]))


@dataclass(frozen=True)
class SeedReport:
    """Per-seed summaries (by seed name, per cooperation mode) and their aggregate over seeds."""

    per_seed: dict[str, dict[str, SetSummary]]
    aggregate: dict[str, dict[str, dict[str, float | list[float] | None]]]
    median_seed: str
    """The seed whose cooperative median total-IAE ratio is the median of the seeds' (lower middle)."""
    runs: list[LayoutRun]


def _mode(cooperative: bool) -> str:
    return "coop" if cooperative else "noncoop"


def seed_report(
    folders: Sequence[Path],
    config: SuiteConfig,
    modes: Sequence[bool] = (False, True),
    baseline: str | ControllerSet = "villela",
    on_run: Callable[[LayoutRun], None] | None = None,
    run: Callable[..., list[LayoutRun]] = run_suite,
) -> SeedReport:
    """Run the suite for the baseline and every seed's set (with ``run``: :func:`run_suite` in this
    process, or a Ray runner with its signature); figures per seed and over seeds."""
    sets = [seed_set(Path(f)) for f in folders]
    names = [s.name for s in sets]
    if len(set(names)) != len(names):
        raise ValueError(f"--seeds: folder names must be unique, got {names}")
    runs = run(config, [baseline, *sets], modes, on_run=on_run)
    baseline_name = baseline if isinstance(baseline, str) else baseline.name
    summaries = summarise(runs, baseline=baseline_name)
    per_seed: dict[str, dict[str, SetSummary]] = {name: {} for name in names}
    for summary in summaries:
        if summary.controllers in per_seed:
            per_seed[summary.controllers][_mode(summary.cooperative)] = summary
    aggregate: dict[str, dict[str, dict[str, float | list[float] | None]]] = {}
    for mode in (_mode(m) for m in modes):
        aggregate[mode] = {}
        for figure in FIGURES:
            raw = [getattr(per_seed[n][mode], figure) for n in names]
            values = [float(v) for v in raw if v is not None]
            if not values:
                continue
            mean, low, high = bootstrap_mean(values)
            aggregate[mode][figure] = {
                "mean": mean,
                "ci95": [low, high],
                "iqm": interquartile_mean(values),
                "min": min(values),
                "max": max(values),
            }
    key_mode = "coop" if True in modes else "noncoop"
    ranked = sorted(names, key=lambda n: (per_seed[n][key_mode].median_total_iae_ratio or 0.0, n))
    return SeedReport(per_seed, aggregate, ranked[(len(ranked) - 1) // 2], runs)


SEED_HEADER = (
    "seed",
    "coop",
    "beats baseline",
    "median IAE ratio",
    "arrived",
    "success",
    "collisions",
    "stalls (followers)",
    "flips/s max",
)


def seed_table(report: SeedReport) -> str:
    """Per-seed rows, then mean [95 % interval] (IQM) rows, as Markdown."""
    rows = []
    for name, by_mode in report.per_seed.items():
        for mode, s in by_mode.items():
            rows.append(
                [
                    name,
                    mode == "coop",
                    None if s.beats_baseline is None else f"{s.beats_baseline:.0%}",
                    None if s.median_total_iae_ratio is None else round(s.median_total_iae_ratio, 3),
                    f"{s.arrivals}/{s.layouts}",
                    f"{s.successes}/{s.layouts}",
                    s.collisions,
                    f"{s.stalls} ({s.follower_stalls})",
                    round(s.max_flips_per_s, 2),
                ]
            )
    for mode, figures in report.aggregate.items():
        cells = [f"mean [95 % CI] {mode}", mode == "coop"]
        for figure in ("beats_baseline", "median_total_iae_ratio", "arrivals", "successes", "collisions",
                       "stalls", "max_flips_per_s"):
            a = figures.get(figure)
            if a is None:
                cells.append(None)
                continue
            low, high = a["ci95"]  # type: ignore[misc]
            iqm = "" if a["iqm"] is None else f" IQM {a['iqm']:.3g}"
            cells.append(f"{a['mean']:.3g} [{low:.3g}, {high:.3g}]{iqm}")
        rows.append(cells)
    return markdown_table(SEED_HEADER, rows) + f"\n\nmedian seed (cooperative median IAE ratio): {report.median_seed}\n"
