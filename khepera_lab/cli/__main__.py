"""``python -m khepera_lab.cli``: the same as the ``khepera-lab`` command."""

import sys

from khepera_lab.cli.command import main

sys.exit(main())
