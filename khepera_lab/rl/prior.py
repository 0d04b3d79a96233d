"""The warm starts of the recipe: networks fitted to a control law before DDPG fine-tunes them.

**The law priors (the recipe's default, ``TaskConfig.init_law = "villela"``).** The follower's network
is first fitted by regression to Villela's law at the wheel limit (v_max = the wheel limit, K_r 0.05 m,
ω_max π/2) on the follower task's own states, and the cooperative leader's to the paper's eq. 6 at the
wheel limit, V = sat(K_p·d − K_f·d_s) with its turn rate scaled alike, K_f = ``init_wait_gain``, its
turn kept at the wheel limit (:func:`keep_turn`, :func:`fit_law_prior`). DDPG then fine-tunes each on
its reward, anchored to its start (``DDPGConfig.anchor_weight``), and the validation keeps the best
snapshot, the start included; a run's ``config.json`` says which (``kept_step``) and how close the fit
came (``prior``). Why: the recipe's followers trained from scratch never drove their wheels at the limit
(0.0875 m/s 0.3 m behind a slot), so no leader fast enough for the `obstacles` ISE bar could be followed
(``benchmarks/obstacles_bar.py``); and fine-tuning alone never grew a waiting leader out of a follower,
whose network has no d_s input (``README.md``, the recipe's history).

**The waiting priors (``init_policy`` with ``init_wait_gain``, the recipe before turn 43).** A leader
started from a trained follower is fitted to that follower's wheel speeds scaled by a waiting factor
(:func:`fit_waiting_prior`), in one of two forms (``TaskConfig.init_wait_form``): ``divide``, both
wheels divided by ``1 + gain·d_s``, which slows the leader as much far from its goal as near it; and
``subtract``, eq. 6's share of the free speed, min(v_max, K_p·d − gain·d_s) / min(v_max, K_p·d), which
lets a leader far from its goal drive on and makes it wait where d is small.

Either way the policy stays one MLP of the usual shape, so every export path (numpy, ONNX, C) carries
the law and the waiting with it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from khepera_lab.controllers.base import Observation
from khepera_lab.controllers.ddpg import ActorSpec, NumpyActor
from khepera_lab.controllers.villela import VillelaController
from khepera_lab.model.robot import saturate_wheels
from khepera_lab.model.scenario import VillelaControllerConfig
from khepera_lab.rl.ddpg import Actor, copy_matching

__all__ = ["fit_law_prior", "fit_waiting_prior", "keep_turn", "villela_actions", "waiting_actions"]

EXPLORATION_SIGMA = 0.2
"""Gaussian noise on the prior's actions while its states are collected (a share of the wheel
limit): the fit covers states next to the prior's own path, where fine-tuning starts from."""


LAW_DOCKING_RADIUS = 0.05
"""K_r (m) of the laws the priors use: Villela's default, so K_p = wheel_limit / K_r."""
LAW_TURN_RATE = math.pi / 2
"""ω_max (rad/s) of the follower's law prior (Villela's law at the wheel limit)."""
LAW_STOP_RADIUS = 0.005
"""The follower law prior stops within this distance (m) of its target, as the scenarios' followers."""

FOLLOWER_FIT = {"updates": 8_000, "learning_rate": 1e-3, "schedule": "constant"}
"""How the follower's network is fitted to eq. 4 (Adam updates of 256 rows, its rate, constant)."""
LEADER_FIT = {"updates": 30_000, "learning_rate": 3e-3, "schedule": "cosine"}
"""How the cooperative leader's network is fitted to eq. 6: longer, from a higher rate annealed to 0
(cosine). Eq. 6 is a ramp in d and d_s both, and the fit sees four times the rows. With the
follower's settings the fitted leader drove 9.4 mm/s (RMS) off eq. 6 along its own `obstacles` path
and waited less than eq. 6 where d_s > 0.6 m, enough to lift follower_1's IAE from eq. 6's 8.06 to
10.76 (Villela's is 9.22); with these, 1.2 mm/s and 7.82 (``README.md``, measured once on seed 0)."""


def waiting_actions(
    follower: NumpyActor,
    names: tuple[str, ...],
    observations: np.ndarray,
    gain: float,
    form: str = "divide",
) -> np.ndarray:
    """The prior's wheel speeds (N × 2, m/s) at leader observations (N × len(names)): the follower's
    action on the inputs it knows, both wheels scaled by the waiting factor of ``form`` (``divide``:
    1 / (1 + gain·d_s); ``subtract``: eq. 6's share of the free speed, see the module). Forward speed
    and turning rate fall together, so the leader keeps the follower's path (the same curvature, so the
    same clearance of obstacles) and only goes along it more slowly; in the leader's frame its turning
    also swings its followers' slots (ρ·ω), which a forward-only slow-down would leave at full rate."""
    columns = [names.index(name) for name in follower.observation_names]
    wheels = np.atleast_2d(follower(observations[:, columns]))
    d_s = np.maximum(observations[:, names.index("d_s")], 0.0)
    if form == "divide":
        factor = 1.0 / (1.0 + gain * d_s)
    elif form == "subtract":
        limit = follower.spec.wheel_limit
        d = np.maximum(observations[:, names.index("d")], 0.0)
        free = np.minimum(limit, limit / LAW_DOCKING_RADIUS * d)
        slowed = np.clip(limit / LAW_DOCKING_RADIUS * d - gain * d_s, 0.0, limit)
        factor = np.where(free > 0.0, slowed / np.maximum(free, 1e-12), 0.0)
    else:
        raise ValueError(f"init_wait_form {form!r}: 'divide' or 'subtract'")
    return wheels * factor[:, None]


def keep_turn(v_left: float, v_right: float, limit: float) -> tuple[float, float]:
    """Wheel speeds within ``limit`` that keep the commanded turn rate, giving up forward speed instead
    (clipping each wheel alone, as the motors do, gives up the turn: at the wheel limit Villela's law
    then turns at half its rate and loops a robot whose goal lies behind it far away before it comes
    back). A turn beyond the limit itself is turned on the spot at the limit."""
    forward, half = 0.5 * (v_left + v_right), 0.5 * (v_right - v_left)
    if abs(half) >= limit:
        half = math.copysign(limit, half)
        return -half, half
    if abs(forward) + abs(half) > limit:
        forward = math.copysign(limit - abs(half), forward)
    return forward - half, forward + half


def villela_actions(
    names: tuple[str, ...],
    observations: np.ndarray,
    wheel_limit: float,
    axle_length: float,
    k_f: float = 0.0,
    floor: float = 0.0,
    turn_first: bool = False,
) -> np.ndarray:
    """Villela's law at the wheel limit (v_max = ``wheel_limit``, K_r :data:`LAW_DOCKING_RADIUS`,
    ω_max :data:`LAW_TURN_RATE`, stop radius :data:`LAW_STOP_RADIUS`), the lab's own controller,
    saturated as the lab saturates it: the wheel speeds (N × 2, m/s) at observations (N × len(names),
    with e and d).

    With a d_s input it is the cooperative leader's eq. 6 with gain ``k_f`` (1/s), whose forward speed
    V and turn rate fall together (V / V_0 of its free speed V_0), except that V stays at least
    min(``floor``, V_0): eq. 6 alone stands a leader still wherever K_f·d_s ≥ K_p·d, and a formation whose
    slots are out of reach where it stands (behind a wall, say) then never closes and never frees it.
    ``turn_first`` saturates by :func:`keep_turn` instead of wheel by wheel.

    The floor is the rule of ``VillelaControllerConfig.floor``, computed here by scaling eq. 4's wheels
    rather than through the controller: the two differ by up to 1.4e-17 m/s (rounding), and the
    shipped weights were fitted to these targets, which their bit-for-bit reproduction needs."""
    config = VillelaControllerConfig(
        v_max=wheel_limit, k_r=LAW_DOCKING_RADIUS, omega_max=LAW_TURN_RATE, stop_radius=LAW_STOP_RADIUS, k_f=k_f
    )
    law = VillelaController(config, axle_length)
    e, d = names.index("e"), names.index("d")
    d_s = names.index("d_s") if "d_s" in names else None

    def wheels(row: np.ndarray) -> tuple[float, float]:
        free = law.wheel_speeds(Observation(d=float(row[d]), e=float(row[e])))
        waiting = 0.0 if d_s is None else max(float(row[d_s]), 0.0)
        if waiting == 0.0:
            return free
        free_speed = law.linear_speed(float(row[d]))
        if free_speed <= 0.0:
            return free
        speed = max(law.linear_speed(float(row[d]), waiting), min(floor, free_speed))
        return free[0] * speed / free_speed, free[1] * speed / free_speed

    saturate = keep_turn if turn_first else saturate_wheels
    return np.array([saturate(*wheels(row), wheel_limit) for row in np.atleast_2d(observations)]).reshape(-1, 2)


def _collect(env: Any, teacher: Callable[[np.ndarray], np.ndarray], episodes: int, seed: int) -> np.ndarray:
    """The observations over ``episodes`` episodes of ``env`` driven by ``teacher`` (observations N × k
    to wheel speeds N × 2, m/s) plus Gaussian noise of :data:`EXPLORATION_SIGMA` of the wheel limit."""
    rng = np.random.default_rng(seed)
    limit = env.wheel_limit
    states = []
    for episode in range(episodes):
        observation, _ = env.reset(seed=seed + episode)
        done = False
        while not done:
            states.append(np.asarray(observation, dtype=np.float64))
            action = teacher(states[-1][None, :])[0]
            action = np.clip(action + rng.normal(0.0, EXPLORATION_SIGMA * limit, 2), -limit, limit)
            observation, _, terminated, truncated, _ = env.step(action.astype(np.float32))
            done = terminated or truncated
    return np.array(states)


def _regress(
    spec: ActorSpec,
    inputs: np.ndarray,
    targets: np.ndarray,
    fit: np.ndarray,
    seed: int,
    updates: int,
    batch_size: int,
    learning_rate: float,
    start: NumpyActor | None = None,
    schedule: str = "constant",
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The layers of an actor of ``spec`` (from ``start``'s matching weights, if given) fitted by Adam to
    the tanh outputs ``targets`` (in [-1, 1]) at ``inputs``, on the rows ``fit``; seeded by ``seed``.
    ``schedule``: the rate stays ``learning_rate`` (``constant``) or falls from it to 0 (``cosine``)."""
    torch.manual_seed(seed)
    actor = Actor(spec)
    if start is not None:
        copy_matching(actor, spec, start)
    optimiser = torch.optim.Adam(actor.parameters(), lr=learning_rate)
    annealing = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, updates) if schedule == "cosine" else None
    x = torch.as_tensor(inputs, dtype=torch.float32)
    y = torch.as_tensor(targets, dtype=torch.float32)
    generator = torch.Generator().manual_seed(seed)
    fit_index = torch.as_tensor(fit)
    for _ in range(updates):
        batch = fit_index[torch.randint(len(fit), (batch_size,), generator=generator)]
        loss = ((actor(x[batch]) - y[batch]) ** 2).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        if annealing is not None:
            annealing.step()
    return actor.layers()


def _redraw_d_s(rows: np.ndarray, spec: ActorSpec, column: int, rng: np.random.Generator) -> np.ndarray:
    """``rows`` with d_s (``column``) redrawn uniformly from 0 up to its clip (in place; returned)."""
    rows[:, column] = rng.uniform(0.0, spec.observation_high[column], len(rows))
    return rows


def _every_d_s(states: np.ndarray, spec: ActorSpec, column: int, rng: np.random.Generator) -> np.ndarray:
    """A leader's fit rows: ``states`` as collected, then each with d_s (``column``) redrawn uniformly up
    to its clip, then each with d_s = 0, so that the fit sees every d_s at every place."""
    redrawn, formed = _redraw_d_s(states.copy(), spec, column, rng), states.copy()
    formed[:, column] = 0.0
    return np.concatenate([states, redrawn, formed])


def fit_waiting_prior(
    follower: NumpyActor,
    spec: ActorSpec,
    env: Any,
    gain: float,
    seed: int,
    episodes: int = 8,
    updates: int = 4000,
    batch_size: int = 256,
    learning_rate: float = 1e-3,
    form: str = "divide",
) -> tuple[NumpyActor, dict[str, Any]]:
    """The leader network (``spec``, the follower's hidden sizes) fitted to the prior; and the fit's
    report: states, and the RMS wheel-speed error (m/s) on a tenth of the rows held out of the fit,
    overall and with their d_s set to 0 (where the prior is the follower itself). A held-out row's
    other copies (the same state with another d_s) may be in the fit: the figure says how well the
    network represents the prior, not how it generalises to new places.

    The states are the leader task's (``env``, a :class:`~khepera_lab.rl.formation_env.
    CooperativeLeaderEnv`) under the prior, each also with d_s redrawn uniformly up to its clip (so the
    fit sees every d_s at every place) and with d_s = 0 (the formation in place, where the prior is the
    follower and must drive as well as it does). The network starts from the follower's weights (d_s
    column zero) and is fitted by Adam on the mean squared error of its tanh outputs. Seeded by
    ``seed``. ``form`` is the waiting's form (:func:`waiting_actions`)."""
    if spec.output != "wheels" or follower.spec.output != "wheels":
        raise ValueError(f"init_wait_gain: the prior is fitted to wheel outputs, not {spec.output!r}")
    if "d_s" not in spec.observation_names:
        raise ValueError("init_wait_gain: the policy has no d_s input (only a cooperative leader waits)")
    names = tuple(spec.observation_names)
    column = names.index("d_s")

    def prior(observations: np.ndarray) -> np.ndarray:
        return waiting_actions(follower, names, observations, gain, form)

    states = _collect(env, prior, episodes, seed)
    rng = np.random.default_rng(seed)
    inputs = _every_d_s(states, spec, column, rng)
    targets = np.clip(prior(inputs) / spec.wheel_limit, -0.999, 0.999)
    order = rng.permutation(len(inputs))
    held = order[: len(order) // 10]
    fit = order[len(order) // 10 :]
    layers = _regress(spec, inputs, targets, fit, seed, updates, batch_size, learning_rate, start=follower)

    fitted = NumpyActor(spec, layers, "waiting prior")
    error = (fitted(inputs[held]) - targets[held] * spec.wheel_limit) ** 2
    at_rest = inputs[held].copy()
    at_rest[:, column] = 0.0
    rest_error = (fitted(at_rest) - prior(at_rest)) ** 2
    report = {
        "wait_gain": gain,
        "wait_form": form,
        "states": len(inputs),
        "fit_rms_m_s": round(float(np.sqrt(error.mean())), 5),
        "fit_rms_at_d_s_0_m_s": round(float(np.sqrt(rest_error.mean())), 5),
    }
    return fitted, report


def fit_law_prior(
    spec: ActorSpec,
    env: Any,
    seed: int,
    axle_length: float,
    k_f: float = 0.0,
    floor: float = 0.0,
    episodes: int = 40,
    updates: int | None = None,
    batch_size: int = 256,
    learning_rate: float | None = None,
    schedule: str | None = None,
) -> tuple[NumpyActor, dict[str, Any]]:
    """A network (``spec``) fitted to Villela's law at the wheel limit (:func:`villela_actions`) on the
    task's own states (``env``, episodes driven by the law plus noise); and the fit's report (the law,
    states, the regression's settings, the RMS wheel-speed error in m/s on a tenth of the states held
    out). Seeded by ``seed``. The regression's ``updates``,
    ``learning_rate`` and ``schedule`` default to the role's (:data:`FOLLOWER_FIT`, :data:`LEADER_FIT`).

    A follower's network (inputs e and d) is fitted to eq. 4. A cooperative leader's (a d_s input too)
    is fitted to eq. 6 with gain ``k_f`` and the speed ``floor`` (m/s), its turn kept at the wheel limit
    (:func:`villela_actions` with ``turn_first``): as :func:`fit_waiting_prior` does, every state also
    appears with d_s redrawn uniformly up to its clip and with d_s = 0, so the fit sees every d_s at
    every place and the leader with its formation in place drives as the follower law does; and once
    more with its heading and d_s redrawn, so the fit sees a leader turned away from its goal."""
    if spec.output != "wheels":
        raise ValueError(f"init_law: the prior is fitted to wheel outputs, not {spec.output!r}")
    names = tuple(spec.observation_names)
    if "e" not in names or "d" not in names:
        raise ValueError("init_law: a policy with e and d inputs is fitted to the law")

    leader = "d_s" in names

    def law(observations: np.ndarray) -> np.ndarray:
        return villela_actions(names, observations, spec.wheel_limit, axle_length, k_f, floor, turn_first=leader)

    role_fit = LEADER_FIT if leader else FOLLOWER_FIT
    updates = role_fit["updates"] if updates is None else updates
    learning_rate = role_fit["learning_rate"] if learning_rate is None else learning_rate
    schedule = role_fit["schedule"] if schedule is None else schedule
    if schedule not in ("constant", "cosine"):
        raise ValueError(f"schedule {schedule!r}: 'constant' or 'cosine'")
    collected = _collect(env, law, episodes, seed)
    rng = np.random.default_rng(seed)
    inputs = collected
    if leader:
        # Every d_s at every place, and every heading: a leader its followers' avoidance turned round,
        # its goal behind it, is rare on the law's own path and was where the fit was worst.
        column = names.index("d_s")
        headings = collected.copy()
        headings[:, names.index("e")] = rng.uniform(-math.pi, math.pi, len(collected))
        headings = _redraw_d_s(headings, spec, column, rng)
        inputs = np.concatenate([_every_d_s(collected, spec, column, rng), headings])
    targets = np.clip(law(inputs) / spec.wheel_limit, -0.999, 0.999)
    order = rng.permutation(len(inputs))
    held, fit = order[: len(order) // 10], order[len(order) // 10 :]
    layers = _regress(spec, inputs, targets, fit, seed, updates, batch_size, learning_rate, schedule=schedule)
    fitted = NumpyActor(spec, layers, "law prior")
    error = (fitted(inputs[held]) - law(inputs[held])) ** 2
    report = {
        "law": "villela",
        "v_max_m_s": spec.wheel_limit,
        "k_r_m": LAW_DOCKING_RADIUS,
        "omega_max_rad_s": round(LAW_TURN_RATE, 6),
        **({"k_f": k_f, "floor_m_s": floor, "saturation": "turn first"} if leader else {}),
        "states": len(inputs),
        "fit_updates": updates,
        "fit_learning_rate": learning_rate,
        "fit_schedule": schedule,
        "fit_rms_m_s": round(float(np.sqrt(error.mean())), 5),
    }
    return fitted, report
