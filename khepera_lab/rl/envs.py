"""Gymnasium and PettingZoo environments: thin adapters over :class:`~khepera_lab.sim.simulation.Simulation`.

There is no second simulator here. Each environment draws an episode (random start poses, target,
obstacles: :class:`~khepera_lab.rl.episodes.EpisodeSampler`), builds its
:class:`~khepera_lab.model.scenario.Scenario`, runs it in a real ``Simulation`` (pymunk world, Braitenberg
layer when enabled, saturation at the wheel limit), and drives the learning robots through
:meth:`Simulation.install_controller` with a controller that returns the agent's action. Observations and
rewards after an action come from :meth:`Simulation.observe` and :mod:`khepera_lab.sim.rewards`, the code
path of the Frames: they equal what the next ``Frame`` reports. Observations are named features
(:mod:`khepera_lab.controllers.features`), the same names a policy checkpoint lists as its inputs.

* :class:`GoToTargetEnv` (``KheperaGoToTarget-v0``) -- one robot's position control (a follower, or a
  non-cooperative leader).
* :class:`FormationEnv` -- the leader-follower formation as a PettingZoo ``ParallelEnv``.
* :class:`CooperativeLeaderEnv` (``KheperaCooperativeLeader-v0``) -- the leader's view of
  ``FormationEnv`` as a Gymnasium env, the followers driven by a fixed (trained) follower policy; this is
  what the cooperative leader trains on.

Each is built from its settings (:class:`~khepera_lab.rl.config.GoToTargetConfig`,
:class:`~khepera_lab.rl.config.FormationEnvConfig`), from a training task
(:class:`~khepera_lab.rl.config.TaskConfig`), or from keyword arguments that change the defaults.
The Gymnasium ids are registered when ``khepera_lab.rl`` is imported (:mod:`khepera_lab.rl.registration`).
"""

from khepera_lab.rl.common import IR_EXTRA, ActionController
from khepera_lab.rl.config import FormationEnvConfig, GoToTargetConfig
from khepera_lab.rl.formation_env import CooperativeLeaderEnv, FormationEnv, Policy, load_follower_policy
from khepera_lab.rl.go_to_target import GoToTargetEnv

__all__ = [
    "IR_EXTRA",
    "ActionController",
    "CooperativeLeaderEnv",
    "FormationEnv",
    "FormationEnvConfig",
    "GoToTargetConfig",
    "GoToTargetEnv",
    "Policy",
    "load_follower_policy",
]
