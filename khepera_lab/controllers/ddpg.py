"""The DDPG controller: a trained actor MLP evaluated in numpy (no torch at inference, SPEC §5).

A checkpoint is one safetensors file. Its tensors are the actor's layers, ``layer_{k}.weight`` (out×in)
and ``layer_{k}.bias``; its metadata holds ``format`` (:data:`CHECKPOINT_FORMAT`) and ``actor``, a JSON
object with everything inference needs, so that a checkpoint that does not fit is refused, not misread:

* ``observation_names``: the inputs in order, each a feature of
  :data:`khepera_lab.controllers.features.FEATURES` (the table says what each is and how it is read):
  ``e`` and ``d`` (the heading and distance errors), ``d_fine`` (d again, for a finer input scale near
  the target), ``d_s`` (what a cooperative leader is told of its followers), ``ir_0`` .. ``ir_7`` (the
  IR distances, m);
* ``observation_low``/``observation_high``: each input is clipped to this range, then divided by
  ``observation_scale`` (so e/pi, d/d_clip: inputs beyond the trained range act like its edge; a
  training run takes them from the table's ``clip`` settings);
* ``hidden_sizes``, ``activation`` (``relu``) and ``wheel_limit``: the output is
  ``wheel_limit · tanh(last layer)`` = (v_L, v_R) in m/s;
* ``output`` (absent: ``wheels``, as above): ``unicycle`` reads the two tanh outputs as (forward, turn)
  shares of the limit, v_L = limit·(f − t), v_R = limit·(f + t), both scaled down together past the
  limit (:func:`unicycle_wheels`): full speed ahead is (1, 0), where the turn still has a gradient.

The scenario's ``DDPGControllerConfig`` names the policy that drives the robot from (e, d), and the
one a cooperative leader uses from (e_l, d_l, d_s); names are shipped policies in ``assets/policies``.
"""

from __future__ import annotations

import json
import math
import os
import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from khepera_lab.controllers.base import Observation, register_controller
from khepera_lab.controllers.features import (
    FEATURE_NAMES,
    POSITION_FEATURES,
    Reading,
    feature_values,
)
from khepera_lab.model.assets import resolve_policy
from khepera_lab.model.robot import KheperaIV
from khepera_lab.model.scenario import DDPGControllerConfig
from khepera_lab.model.validation import nesting_depth, shown

CHECKPOINT_FORMAT = "khepera-lab-ddpg-actor/1"
MAX_METADATA_BYTES = 200_000
MAX_HIDDEN = 1024
MAX_LAYERS = 8
_ACTIVATIONS = {"relu": lambda x: np.maximum(x, 0.0), "tanh": np.tanh}


def input_values(names: Sequence[str], observation: Observation) -> list[float]:
    """The values of the named inputs for one robot's observation. An observation without IR readings
    (a control surface sampled over (e, d) alone) reads as nothing in range
    (:data:`~khepera_lab.controllers.features.NOTHING_SEEN`, which the actor clips to the top of its
    trained range)."""
    reading = Reading(observation.e, observation.d, observation.d_s, observation.ir_distance)
    return feature_values(names, reading)


OUTPUTS = ("wheels", "unicycle")
STILL_TARGET_SPEED = 0.002
"""A target that moved no faster than this (m/s) since the last control step stands still (a slot moves
at its leader's speed, centimetres a second; a parked one not at all). Noise on the leader's measured
pose moves its followers' slots, so with position noise a follower may never settle."""


def unicycle_wheels(raw: np.ndarray) -> np.ndarray:
    """(forward, turn) shares in [-1, 1] (… × 2) as wheel shares: (f − t, f + t), both divided by the
    larger of 1 and their largest magnitude, so the curvature asked for is kept at the limit."""
    raw = np.clip(np.asarray(raw, dtype=np.float64), -1.0, 1.0)
    forward, turn = raw[..., 0], raw[..., 1]
    left, right = forward - turn, forward + turn
    scale = np.maximum(1.0, np.maximum(np.abs(left), np.abs(right)))
    return np.stack([left / scale, right / scale], axis=-1)


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and what is wrong with it."""


@dataclass(frozen=True)
class ActorSpec:
    """What the numpy actor needs besides its weights; stored as JSON in the checkpoint's metadata."""

    observation_names: tuple[str, ...]
    observation_low: tuple[float, ...]
    observation_high: tuple[float, ...]
    observation_scale: tuple[float, ...]
    hidden_sizes: tuple[int, ...]
    wheel_limit: float
    activation: str = "relu"
    extra: dict[str, Any] = field(default_factory=dict)
    output: str = "wheels"
    """How the two tanh outputs become wheel speeds: ``wheels`` (each is a wheel) or ``unicycle``."""

    def wheels(self, raw: np.ndarray) -> np.ndarray:
        """The wheel speeds (m/s) of the network's tanh outputs ``raw`` (… × 2)."""
        return self.wheel_limit * (unicycle_wheels(raw) if self.output == "unicycle" else np.asarray(raw))

    def to_json(self) -> str:
        data = {
            "observation_names": list(self.observation_names),
            "observation_low": list(self.observation_low),
            "observation_high": list(self.observation_high),
            "observation_scale": list(self.observation_scale),
            "hidden_sizes": list(self.hidden_sizes),
            "wheel_limit": self.wheel_limit,
            "activation": self.activation,
            "extra": self.extra,
        }
        if self.output != "wheels":  # absent for wheels: the files of the shipped recipe stay as they were
            data["output"] = self.output
        return json.dumps(data, sort_keys=True)

    @classmethod
    def from_json(cls, text: str, source: str) -> ActorSpec:
        if len(text) > MAX_METADATA_BYTES:
            raise CheckpointError(f"{source}: the actor metadata is larger than {MAX_METADATA_BYTES} bytes")
        try:
            data = json.loads(text)
            if nesting_depth(data) > 4:
                raise CheckpointError(f"{source}: the actor metadata is nested too deeply")
            spec = cls(
                observation_names=tuple(str(n) for n in data["observation_names"]),
                observation_low=tuple(float(v) for v in data["observation_low"]),
                observation_high=tuple(float(v) for v in data["observation_high"]),
                observation_scale=tuple(float(v) for v in data["observation_scale"]),
                hidden_sizes=tuple(int(v) for v in data["hidden_sizes"]),
                wheel_limit=float(data["wheel_limit"]),
                activation=str(data.get("activation", "relu")),
                extra=dict(data.get("extra", {})),
                output=str(data.get("output", "wheels")),
            )
        except CheckpointError:
            raise
        except (
            json.JSONDecodeError,
            KeyError,
            TypeError,
            ValueError,
            RecursionError,
            AttributeError,
        ) as error:
            raise CheckpointError(f"{source}: the actor metadata is malformed ({shown(error)})") from None
        n = len(spec.observation_names)
        unknown = [name for name in spec.observation_names if name not in FEATURE_NAMES]
        if unknown or not 1 <= n <= len(FEATURE_NAMES):
            raise CheckpointError(
                f"{source}: unknown policy inputs {shown(unknown)} (known: {', '.join(FEATURE_NAMES)})"
            )
        if len(spec.hidden_sizes) > MAX_LAYERS or any(not 1 <= h <= MAX_HIDDEN for h in spec.hidden_sizes):
            raise CheckpointError(f"{source}: hidden sizes {shown(list(spec.hidden_sizes))} are out of range")
        for name in ("observation_low", "observation_high", "observation_scale"):
            if len(getattr(spec, name)) != n:
                raise CheckpointError(
                    f"{source}: {name} has {len(getattr(spec, name))} values for {n} inputs"
                )
        values = spec.observation_low + spec.observation_high + spec.observation_scale + (spec.wheel_limit,)
        if not all(math.isfinite(v) for v in values):
            raise CheckpointError(f"{source}: the actor metadata holds a non-finite number")
        if any(s <= 0 for s in spec.observation_scale) or spec.wheel_limit <= 0:
            raise CheckpointError(f"{source}: observation_scale and wheel_limit must be positive")
        if spec.activation not in _ACTIVATIONS:
            raise CheckpointError(f"{source}: unknown activation {spec.activation!r}")
        if spec.output not in OUTPUTS:
            raise CheckpointError(f"{source}: unknown output {shown(spec.output)} (known: {', '.join(OUTPUTS)})")
        return spec


class NumpyActor:
    """The deterministic policy (v_L, v_R) = wheels(tanh(MLP(normalised observation))), in float64 numpy
    (``ActorSpec.wheels``: the limit times the outputs, or their unicycle reading)."""

    def __init__(
        self, spec: ActorSpec, layers: Sequence[tuple[np.ndarray, np.ndarray]], source: str = "actor"
    ):
        self.spec = spec
        self.source = source
        self.layers = [(np.asarray(w, dtype=np.float64), np.asarray(b, dtype=np.float64)) for w, b in layers]
        self._low = np.asarray(spec.observation_low)
        self._high = np.asarray(spec.observation_high)
        self._scale = np.asarray(spec.observation_scale)
        self._activation = _ACTIVATIONS[spec.activation]

    @property
    def observation_names(self) -> tuple[str, ...]:
        return self.spec.observation_names

    def __call__(self, observation: Sequence[float] | np.ndarray) -> np.ndarray:
        """(v_L, v_R) in m/s for one observation (or a batch, one observation per row)."""
        x = np.asarray(observation, dtype=np.float64)
        if x.shape[-1:] != (len(self._low),):
            raise ValueError(
                f"{self.source}: expects {len(self._low)} inputs {list(self.observation_names)}, "
                f"got shape {x.shape}"
            )
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{self.source}: observation is not finite: {x.tolist()}")
        x = np.clip(x, self._low, self._high) / self._scale
        last = len(self.layers) - 1
        for k, (weight, bias) in enumerate(self.layers):
            x = x @ weight.T + bias
            x = np.tanh(x) if k == last else self._activation(x)
        return self.spec.wheels(x)


def save_actor_checkpoint(
    path: str | Path,
    spec: ActorSpec,
    layers: Sequence[tuple[np.ndarray, np.ndarray]],
    metadata: dict[str, str] | None = None,
) -> Path:
    """Write an actor as safetensors (never a pickle); ``metadata`` adds string entries (e.g. the config)."""
    from safetensors.numpy import save_file

    tensors = {}
    for k, (weight, bias) in enumerate(layers):
        tensors[f"layer_{k}.weight"] = np.ascontiguousarray(weight, dtype=np.float32)
        tensors[f"layer_{k}.bias"] = np.ascontiguousarray(bias, dtype=np.float32)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file(
        tensors, str(tmp), metadata={**(metadata or {}), "format": CHECKPOINT_FORMAT, "actor": spec.to_json()}
    )
    _sort_header(tmp)
    tmp.replace(path)
    return path


def _sort_header(path: Path) -> None:
    """Rewrite a safetensors file's JSON header with its keys sorted. safetensors writes the metadata
    from a hash map, in an order that changes from one write to the next, so the same weights would give
    different files; sorted, the same actor is the same bytes. The tensor offsets are relative to the
    data, which is left as it is; the header is padded with spaces to 8 bytes, as safetensors does."""
    import json
    import struct

    raw = path.read_bytes()
    (size,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + size])
    if "__metadata__" in header:
        header["__metadata__"] = dict(sorted(header["__metadata__"].items()))
    text = json.dumps(dict(sorted(header.items())), separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    path.write_bytes(struct.pack("<Q", len(text)) + text + raw[8 + size :])


def load_actor_checkpoint(path: str | Path) -> NumpyActor:
    """Read and validate an actor checkpoint; raises :class:`CheckpointError` naming the problem."""
    from safetensors import safe_open

    source = str(path)
    try:
        with safe_open(source, framework="numpy") as handle:
            metadata = handle.metadata() or {}
            tensors = {key: handle.get_tensor(key) for key in handle.keys()}  # noqa: SIM118
    except FileNotFoundError:
        raise CheckpointError(f"{source}: no such checkpoint file") from None
    except Exception as error:  # safetensors raises its own error types for a truncated or foreign file
        raise CheckpointError(f"{source}: not a readable safetensors checkpoint ({error})") from None
    if metadata.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{source}: not a khepera-lab DDPG actor (format {metadata.get('format')!r}, "
            f"expected {CHECKPOINT_FORMAT!r})"
        )
    spec = ActorSpec.from_json(metadata.get("actor", ""), source)
    sizes = (len(spec.observation_names), *spec.hidden_sizes, 2)
    layers = []
    for k in range(len(sizes) - 1):
        weight, bias = tensors.get(f"layer_{k}.weight"), tensors.get(f"layer_{k}.bias")
        if weight is None or bias is None:
            raise CheckpointError(f"{source}: layer {k} is missing (expected {len(sizes) - 1} layers)")
        if weight.shape != (sizes[k + 1], sizes[k]) or bias.shape != (sizes[k + 1],):
            raise CheckpointError(
                f"{source}: layer {k} has weight {weight.shape} and bias {bias.shape}, expected "
                f"({sizes[k + 1]}, {sizes[k]}) and ({sizes[k + 1]},) for inputs "
                f"{list(spec.observation_names)} and hidden sizes {list(spec.hidden_sizes)}"
            )
        if not (np.all(np.isfinite(weight)) and np.all(np.isfinite(bias))):
            raise CheckpointError(f"{source}: layer {k} holds NaN or infinite weights")
        layers.append((weight, bias))
    if len(tensors) != 2 * len(layers):
        raise CheckpointError(
            f"{source}: unexpected tensors {sorted(tensors)} for a {len(layers)}-layer actor"
        )
    return NumpyActor(spec, layers, source)


_CACHE: OrderedDict[tuple[str, int, int], NumpyActor] = OrderedDict()
_CACHE_LOCK = threading.Lock()
CACHED_POLICIES = 64
"""Actors :func:`load_policy` keeps, the least recently used dropped first (a lab that trains and takes
uploads all day reads many checkpoints; each lesson's snapshots are a new file)."""


def load_policy(name_or_path: str | Path, expected_inputs: Sequence[str] | None = None) -> NumpyActor:
    """A shipped policy by name or a checkpoint by path, cached, checked against the inputs it must take."""
    path = resolve_policy(name_or_path)
    stat = os.stat(path)
    key = (str(path.resolve()), stat.st_mtime_ns, stat.st_size)
    with _CACHE_LOCK:
        actor = _CACHE.get(key)
        if actor is not None:
            _CACHE.move_to_end(key)
    if actor is None:
        actor = load_actor_checkpoint(path)
        with _CACHE_LOCK:
            _CACHE[key] = actor
            while len(_CACHE) > CACHED_POLICIES:
                _CACHE.popitem(last=False)
    if expected_inputs is not None and actor.observation_names != tuple(expected_inputs):
        raise CheckpointError(
            f"{path}: the policy takes inputs {list(actor.observation_names)}, but this use needs "
            f"{list(expected_inputs)}"
        )
    return actor


def check_role(actor: NumpyActor, cooperative: bool) -> NumpyActor:
    """A position policy starts with (e, d) and takes no d_s; a cooperative one takes d_s."""
    names = actor.observation_names
    if names[:2] != POSITION_FEATURES:
        raise CheckpointError(f"{actor.source}: a policy's first inputs must be e, d, got {list(names)}")
    if cooperative and "d_s" not in names:
        raise CheckpointError(
            f"{actor.source}: a cooperative leader's policy must take d_s, got {list(names)}"
        )
    if not cooperative and "d_s" in names:
        raise CheckpointError(f"{actor.source}: a position policy must not take d_s, got {list(names)}")
    return actor


class DDPGController:
    """Wheel speeds from a trained actor: (e, d, ...) -> (v_L, v_R); a cooperative leader uses the
    cooperative policy, which also takes d_s. Each policy's inputs are read off its checkpoint."""

    name = "ddpg"

    def __init__(self, config: DDPGControllerConfig) -> None:
        self.policy = check_role(load_policy(config.policy), cooperative=False)
        self.cooperative_policy = (
            check_role(load_policy(config.cooperative_policy), cooperative=True)
            if config.cooperative_policy is not None
            else None
        )
        self.stop_radius = config.stop_radius
        self.settle_radius = config.settle_radius
        self.settle_release = config.settle_release
        self._last_target: tuple[float, float, float] | None = None
        """The target (x, y) and the time of the last call."""
        self.settled = False
        """Stopped inside ``settle_radius`` of a still target (until it moves or the robot is pushed off)."""

    def wheel_speeds(self, observation: Observation) -> tuple[float, float]:
        settles = self._settles(observation)
        if settles or observation.d < self.stop_radius:
            return 0.0, 0.0
        actor = self.policy
        if observation.cooperative and self.cooperative_policy is not None:
            actor = self.cooperative_policy
        action = actor(input_values(actor.observation_names, observation))
        return float(action[0]), float(action[1])

    def _settles(self, observation: Observation) -> bool:
        """Whether the robot stands still at its parked target this step (see ``settle_radius``)."""
        if self.settle_radius <= 0.0:
            return False
        target = (observation.target_x, observation.target_y, observation.time)
        last, self._last_target = self._last_target, target
        elapsed = target[2] - last[2] if last is not None else 0.0
        still = elapsed > 0 and math.dist(last[:2], target[:2]) <= STILL_TARGET_SPEED * elapsed
        if self.settled:
            self.settled = still and observation.d <= self.settle_release
        else:
            self.settled = still and observation.d < self.settle_radius
        return self.settled

    def reset(self) -> None:
        self._last_target = None
        self.settled = False


@register_controller("ddpg")
def _build(config: DDPGControllerConfig, robot: KheperaIV) -> DDPGController:
    return DDPGController(config)
