"""khepera-lab: cooperative formation control of Khepera IV robots, simulated headless (this package)
and in the browser (the ``app/`` lab).

Importing the package registers its Gymnasium environments (``KheperaGoToTarget-v0``,
``KheperaCooperativeLeader-v0``).
"""

from khepera_lab.rl.registration import register_environments

register_environments()
