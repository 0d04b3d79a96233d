"""The waiting prior of a cooperative leader's warm start (khepera_lab.rl.prior)."""

from __future__ import annotations

import numpy as np
import pytest

from khepera_lab.controllers.ddpg import load_policy
from khepera_lab.rl.config import default_task
from khepera_lab.rl.prior import fit_waiting_prior, waiting_actions
from khepera_lab.rl.train import actor_spec, make_env


def test_the_prior_is_the_follower_at_zero_d_s_and_slows_along_its_path_as_d_s_grows() -> None:
    follower = load_policy("follower")
    task = default_task("leader")
    spec = actor_spec(task, (64, 64))
    names = tuple(spec.observation_names)
    rng = np.random.default_rng(0)
    states = rng.uniform(spec.observation_low, spec.observation_high, (200, len(names)))
    states[:, names.index("d_s")] = 0.0
    plain = follower(states[:, [names.index(n) for n in follower.observation_names]])
    assert np.allclose(waiting_actions(follower, names, states, 3.0), plain)
    states[:, names.index("d_s")] = 1.0
    slowed = waiting_actions(follower, names, states, 3.0)
    # Both wheels divided by 1 + 3·1 = 4: the same path (curvature), a quarter of the pace.
    assert np.allclose(slowed, plain / 4.0)


def test_the_fitted_prior_waits_in_the_network_and_reports_its_fit() -> None:
    follower = load_policy("follower")
    task = default_task("leader")
    spec = actor_spec(task, (64, 64))
    names = tuple(spec.observation_names)
    env = make_env(task)
    fitted, report = fit_waiting_prior(follower, spec, env, 3.0, seed=1, episodes=1, updates=2000)
    assert fitted.observation_names == spec.observation_names
    assert report["states"] == 3 * task.episode_steps and report["wait_gain"] == 3.0
    assert 0.0 < report["fit_rms_m_s"] < 0.02 and 0.0 < report["fit_rms_at_d_s_0_m_s"] < 0.02
    # Heading at its target 1 m ahead, nothing in sight: it drives on at d_s = 0 and nearly stops at 2 m.
    values = {"e": 0.0, "d": 1.0, "d_fine": 0.1, "d_s": 0.0}
    x = np.array([values.get(n, spec.observation_high[i]) for i, n in enumerate(names)])
    free = float(fitted(x).mean())
    x[names.index("d_s")] = 2.0
    waiting = float(fitted(x).mean())
    assert free > 0.06 and waiting < 0.5 * free
    # The same seed gives the same network.
    again, _ = fit_waiting_prior(follower, spec, make_env(task), 3.0, seed=1, episodes=1, updates=2000)
    assert all(np.array_equal(a[0], b[0]) for a, b in zip(fitted.layers, again.layers, strict=True))


def test_the_prior_is_refused_where_nothing_waits() -> None:
    follower = load_policy("follower")
    spec = actor_spec(default_task("follower"), (64, 64))
    with pytest.raises(ValueError, match=r"init_wait_gain.*d_s"):
        fit_waiting_prior(follower, spec, make_env(default_task("leader")), 3.0, seed=0)
