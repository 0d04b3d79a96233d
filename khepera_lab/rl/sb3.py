"""Stable-Baselines3 on the batched worlds: the project's vector envs as an SB3 ``VecEnv``.

SB3 has its own vector API (``stable_baselines3.common.vec_env.VecEnv``): ``step`` returns a list of
info dicts, and a sub-environment whose episode ends is reset at once, its last observation in
``info["terminal_observation"]`` and ``info["TimeLimit.truncated"]`` saying a time limit cut it. The
project's vector envs (:mod:`khepera_lab.rl.vector`) follow Gymnasium's ``AutoresetMode.NEXT_STEP``
instead, so :class:`BatchedVecEnv` starts the finished episodes right after the step that ended them
(``start_finished``: the same episode draws). Needs ``stable-baselines3`` (the ``dev`` and ``bench``
extras)::

    import gymnasium as gym
    from stable_baselines3 import SAC
    from khepera_lab.rl.sb3 import BatchedVecEnv

    envs = BatchedVecEnv(gym.make_vec("KheperaGoToTarget-v4", num_envs=64))
    SAC("MlpPolicy", envs, seed=0).learn(20_000)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvStepReturn

from khepera_lab.rl.vector import CooperativeLeaderVectorEnv, GoToTargetVectorEnv

Batched = GoToTargetVectorEnv | CooperativeLeaderVectorEnv


class BatchedVecEnv(VecEnv):
    """One of the project's batched vector envs (``gymnasium.make_vec(id, num_envs=N)`` of a Khepera
    id, or the env itself) seen through SB3's ``VecEnv`` API. ``seed(s)`` seeds sub-environment k with
    s + k at the next ``reset()``, as SB3's own vector envs do."""

    def __init__(self, env: gym.vector.VectorEnv | Batched) -> None:
        batched = env.unwrapped if isinstance(env, gym.vector.VectorEnv) else env
        if not isinstance(batched, GoToTargetVectorEnv | CooperativeLeaderVectorEnv):
            raise TypeError(
                f"BatchedVecEnv takes one of khepera-lab's batched vector envs, got {type(batched).__name__}"
            )
        self.env: Batched = batched
        self._actions: np.ndarray | None = None
        super().__init__(batched.num_envs, batched.single_observation_space, batched.single_action_space)

    def reset(self) -> np.ndarray:
        seeds = self._seeds if any(seed is not None for seed in self._seeds) else None
        observations, info = self.env.reset(seed=seeds)
        self.reset_infos = self._per_env(info)
        self._reset_seeds()
        self._reset_options()
        return observations

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_async() must come before step_wait()")
        observations, rewards, terminated, truncated, info = self.env.step(self._actions)
        self._actions = None
        infos = self._per_env(info)
        done = terminated | truncated
        if done.any():
            for k in np.flatnonzero(done):
                infos[k]["terminal_observation"] = observations[k].copy()
                infos[k]["TimeLimit.truncated"] = bool(truncated[k] and not terminated[k])
            observations = self.env.start_finished()
        return observations, np.asarray(rewards, dtype=np.float32), done, infos

    def _per_env(self, info: dict[str, Any]) -> list[dict[str, Any]]:
        """Gymnasium's dict of arrays as SB3's list of dicts, one per sub-environment."""
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for key, values in info.items():
            if isinstance(values, np.ndarray) and values.shape[:1] == (self.num_envs,):
                for k in range(self.num_envs):
                    infos[k][key] = values[k].item() if values.ndim == 1 else values[k]
        return infos

    def close(self) -> None:
        self.env.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        value = getattr(self.env, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise AttributeError(f"the batched worlds share their attributes: cannot set {attr_name!r} per sub-environment")

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        raise AttributeError(f"the batched worlds have no per-sub-environment methods ({method_name!r})")

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None for _ in range(self.num_envs)]
