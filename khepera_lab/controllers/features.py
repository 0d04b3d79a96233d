"""The observation features, in one table: what a policy and an environment may observe, by name.

A feature is one number of a robot's view at a control step. Each row of :data:`FEATURES` says

* what it is and its unit;
* its bounds in an environment's observation space, ``low`` and ``high`` (``high`` may depend on the
  arena's diagonal and the IR sensors' range);
* ``clip``: the training setting (a :class:`~khepera_lab.rl.config.TaskConfig` field) that bounds it as
  a policy input; the actor clips the input to ``[low, clip]`` and divides it by ``clip``, so inputs
  beyond the trained range act like its edge. ``e`` has none: its bounds are ±pi;
* ``read``: how its value is read from a robot's errors (e, d, d_s) and IR distances.

Every part of the lab that names features reads this table: the numpy actor and the checkpoint metadata
it validates (:mod:`khepera_lab.controllers.ddpg`), both environments' observation spaces and values
(:mod:`khepera_lab.rl`), and the actor spec a training run writes (:mod:`khepera_lab.rl.train`). A new
feature is one new row here.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

NOTHING_SEEN = 10.0
"""An IR distance far beyond any sensor's range (m): what a view without IR readings reports (the actor
clips it to the top of its trained range, so such a view reads as free space)."""
IR_SENSORS = 8
IR_EXTRA = "ir"
"""An environment's ``extras=("ir",)``: add the IR features to the observation."""


class Reading(NamedTuple):
    """What a feature is read from: one robot's errors and its IR distances (m, firmware order; empty
    when the view has none)."""

    e: float
    d: float
    d_s: float
    ir: Sequence[float]


class Extent(NamedTuple):
    """What an observation space's bounds depend on: the arena's diagonal and the IR range (m)."""

    diagonal: float
    ir_range: float


@dataclass(frozen=True)
class Feature:
    """One row of the table (see the module docstring)."""

    name: str
    meaning: str
    unit: str
    low: float
    high: Callable[[Extent], float]
    clip: str | None
    read: Callable[[Reading], float]
    ir: bool = False
    """Whether reading it needs the IR sensors (the simulation computes them only when asked)."""


def _ir(k: int) -> Feature:
    def read(reading: Reading) -> float:
        return reading.ir[k] if k < len(reading.ir) else NOTHING_SEEN

    return Feature(
        f"ir_{k}", f"IR sensor {k}'s distance to what it sees", "m", 0.0, lambda x: x.ir_range, "ir_clip", read, True
    )


FEATURES: dict[str, Feature] = {
    f.name: f
    for f in (
        Feature("e", "heading error wrap(atan2(dy, dx) - theta)", "rad", -math.pi, lambda x: math.pi, None,
                lambda r: r.e),
        Feature("d", "distance to the target", "m", 0.0, lambda x: x.diagonal, "d_clip", lambda r: r.d),
        Feature("d_fine", "the distance again, clipped finely (the last centimetres)", "m", 0.0,
                lambda x: x.diagonal, "d_fine_clip", lambda r: r.d),
        Feature("d_s", "the followers' summed distance error a cooperative leader is told", "m", 0.0,
                lambda x: 8 * x.diagonal, "d_s_clip", lambda r: r.d_s),
        *(_ir(k) for k in range(IR_SENSORS)),
    )
}  # fmt: skip
"""Every feature, by name, in the canonical order."""
FEATURE_NAMES = tuple(FEATURES)
IR_FEATURES = tuple(name for name, f in FEATURES.items() if f.ir)
POSITION_FEATURES = ("e", "d")
"""What every policy's inputs start with."""
CLIP_SETTINGS = tuple(dict.fromkeys(f.clip for f in FEATURES.values() if f.clip is not None))
"""The training settings that clip the policy's inputs (``d_clip``, ``d_fine_clip``, ``d_s_clip``, ``ir_clip``)."""


def feature_values(names: Sequence[str], reading: Reading) -> list[float]:
    """The named features' values, in order (a name not in :data:`FEATURES` raises KeyError)."""
    return [float(FEATURES[name].read(reading)) for name in names]


def feature_columns(
    names: Sequence[str], e: np.ndarray, d: np.ndarray, d_s: np.ndarray | float, ir: np.ndarray | None
) -> np.ndarray:
    """The named features of a batch of robots, read by the same table as :func:`feature_values`: ``e``
    and ``d`` of shape S, ``ir`` of shape S + (8,) or None; returns S + (len(names),)."""
    columns = () if ir is None else np.moveaxis(ir, -1, 0)  # sensor k is ir_columns[k]
    reading = Reading(e, d, d_s, columns)
    shape = np.shape(e)
    return np.stack([np.broadcast_to(FEATURES[name].read(reading), shape) for name in names], axis=-1)


def uses_ir(names: Sequence[str]) -> bool:
    """Whether any named feature needs the IR sensors."""
    return any(FEATURES[name].ir for name in names)


def observation_bounds(names: Sequence[str], extent: Extent) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of the named features in an environment's observation space, as float32 arrays."""
    low = [FEATURES[name].low for name in names]
    high = [FEATURES[name].high(extent) for name in names]
    return np.array(low, dtype=np.float32), np.array(high, dtype=np.float32)


def policy_bounds(names: Sequence[str], clips: Mapping[str, float]) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(low, high) of the named features as a policy's inputs: ``high`` is each feature's clip setting
    looked up in ``clips`` (e.g. a task's ``d_clip``), or its own bound for ``e``. The actor divides
    each input by its ``high`` (its ``observation_scale``)."""
    extent = Extent(math.inf, math.inf)  # unused: every feature without a clip setting has a fixed bound
    low = tuple(FEATURES[name].low for name in names)
    high = tuple(
        float(clips[f.clip]) if f.clip is not None else f.high(extent) for f in (FEATURES[name] for name in names)
    )
    return low, high


def with_d_s(names: Sequence[str]) -> tuple[str, ...]:
    """A cooperative leader's inputs: a position policy's, with ``d_s`` after e, d."""
    return (*names[:2], "d_s", *names[2:])


def check_feature_names(features: Sequence[str], extras: Sequence[str] = (), *, cooperative: bool) -> tuple[str, ...]:
    """The names an observation holds: ``features`` (starting with e, d, each named at most once), plus
    the IR features not yet named if ``extras`` holds ``"ir"``; ``d_s`` only for a cooperative leader.
    Anything else is refused with a ValueError naming it."""
    unknown_extras = [x for x in extras if x != IR_EXTRA]
    if unknown_extras:
        raise ValueError(f"unknown observation extras {unknown_extras} (known: '{IR_EXTRA}')")
    names = list(features)
    if IR_EXTRA in extras:
        names += [name for name in IR_FEATURES if name not in names]
    unknown = [name for name in names if name not in FEATURES]
    if unknown or tuple(names[:2]) != POSITION_FEATURES or len(set(names)) != len(names):
        raise ValueError(
            f"features must start with e, d and name each of {FEATURE_NAMES} at most once, got {names}"
        )
    if "d_s" in names and not cooperative:
        raise ValueError("only a cooperative leader observes d_s")
    return tuple(names)
