"""A cooperative leader's warm start that already waits for its followers.

The recipe starts the leader from the follower policy, whose network has no d_s input: the new d_s
column starts at zero weights, so the start ignores the formation. Fine-tuning on the cooperative
reward was meant to grow that column, and on the recipe's five seeds it never did in a kept snapshot:
the validation kept the warm start every time (``README.md``, "the recipe's seeds"). Waiting costs
about as much of the leader's error as it saves of the followers', and the learning signal for it
comes through d_s's later fall, many steps after the action.

So the start is given the cooperation of the paper's own law (eq. 6: the leader's speed falls with
d_s) as a prior: the follower's wheel speeds divided by ``1 + gain·d_s`` (its path, more slowly),
fitted into the leader's network (the follower's weights, with the d_s column) by regression on the
leader task's own states. DDPG then fine-tunes it on the cooperative reward, and the validation keeps
the best snapshot, the start included; a run's ``config.json`` says which (``kept_step``) and how close
the fit came (``prior``). The policy stays one MLP of the usual shape, so every export path (numpy,
ONNX, C) carries the waiting with it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from khepera_lab.controllers.ddpg import ActorSpec, NumpyActor
from khepera_lab.rl.ddpg import Actor, copy_matching

__all__ = ["fit_waiting_prior", "waiting_actions"]

EXPLORATION_SIGMA = 0.2
"""Gaussian noise on the prior's actions while its states are collected (a share of the wheel
limit): the fit covers states next to the prior's own path, where fine-tuning starts from."""


def waiting_actions(follower: NumpyActor, names: tuple[str, ...], observations: np.ndarray, gain: float) -> np.ndarray:
    """The prior's wheel speeds (N × 2, m/s) at leader observations (N × len(names)): the follower's
    action on the inputs it knows, both wheels divided by ``1 + gain·d_s``. Forward speed and turning
    rate fall together, so the leader keeps the follower's path (the same curvature, so the same
    clearance of obstacles) and only goes along it more slowly; in the leader's frame its turning also
    swings its followers' slots (ρ·ω), which a forward-only slow-down would leave at full rate."""
    columns = [names.index(name) for name in follower.observation_names]
    wheels = np.atleast_2d(follower(observations[:, columns]))
    slowing = 1.0 + gain * np.maximum(observations[:, names.index("d_s")], 0.0)
    return wheels / slowing[:, None]


def _collect(
    env: Any, follower: NumpyActor, names: tuple[str, ...], gain: float, episodes: int, seed: int
) -> np.ndarray:
    """The leader's observations over ``episodes`` episodes of ``env`` driven by the prior (plus noise)."""
    rng = np.random.default_rng(seed)
    limit = env.wheel_limit
    states = []
    for episode in range(episodes):
        observation, _ = env.reset(seed=seed + episode)
        done = False
        while not done:
            states.append(np.asarray(observation, dtype=np.float64))
            action = waiting_actions(follower, names, states[-1][None, :], gain)[0]
            action = np.clip(action + rng.normal(0.0, EXPLORATION_SIGMA * limit, 2), -limit, limit)
            observation, _, terminated, truncated, _ = env.step(action.astype(np.float32))
            done = terminated or truncated
    return np.array(states)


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
) -> tuple[NumpyActor, dict[str, float]]:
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
    ``seed``."""
    if spec.output != "wheels" or follower.spec.output != "wheels":
        raise ValueError(f"init_wait_gain: the prior is fitted to wheel outputs, not {spec.output!r}")
    if "d_s" not in spec.observation_names:
        raise ValueError("init_wait_gain: the policy has no d_s input (only a cooperative leader waits)")
    names = tuple(spec.observation_names)
    column = names.index("d_s")
    states = _collect(env, follower, names, gain, episodes, seed)
    rng = np.random.default_rng(seed)
    redrawn, formed = states.copy(), states.copy()
    redrawn[:, column] = rng.uniform(0.0, spec.observation_high[column], len(states))
    formed[:, column] = 0.0
    inputs = np.concatenate([states, redrawn, formed])
    targets = np.clip(waiting_actions(follower, names, inputs, gain) / spec.wheel_limit, -0.999, 0.999)
    order = rng.permutation(len(inputs))
    held = order[: len(order) // 10]
    fit = order[len(order) // 10 :]

    torch.manual_seed(seed)
    actor = Actor(spec)
    copy_matching(actor, spec, follower)
    optimiser = torch.optim.Adam(actor.parameters(), lr=learning_rate)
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

    fitted = NumpyActor(spec, actor.layers(), "waiting prior")
    error = (fitted(inputs[held]) - targets[held] * spec.wheel_limit) ** 2
    at_rest = inputs[held].copy()
    at_rest[:, column] = 0.0
    rest_error = (fitted(at_rest) - waiting_actions(follower, names, at_rest, gain)) ** 2
    report = {
        "wait_gain": gain,
        "states": len(inputs),
        "fit_rms_m_s": round(float(np.sqrt(error.mean())), 5),
        "fit_rms_at_d_s_0_m_s": round(float(np.sqrt(rest_error.mean())), 5),
    }
    return fitted, report
