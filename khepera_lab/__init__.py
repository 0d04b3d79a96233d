"""khepera-lab: cooperative formation control of Khepera IV robots, simulated headless (this package)
and in the browser (the ``app/`` lab, installed as ``khepera_lab_app``).

The package reads bottom-up; each layer imports only the layers below it:

``model``        what a run is made of: the robot model, scenarios and their documents, validation, assets
``controllers``  the control laws, controller sets, the policy's observation features, control surfaces
``sim``          the world and its loop: physics, sensors, formation, cooperation, rewards, faults,
                 commands, the Frame, Simulation, Runner
``experiments``  headless runs and what they write: runs, recorder, metrics, layouts, evaluation,
                 robustness, Ray tasks, report, plots, tables
``rl``           Gymnasium/PettingZoo environments, DDPG, training, sweeps (importing it registers the
                 Gymnasium ids ``KheperaGoToTarget-v0`` and ``KheperaCooperativeLeader-v0``)
``cli``          the ``khepera-lab`` command line

Importing ``khepera_lab`` itself imports none of them.
"""
