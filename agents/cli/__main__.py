"""``python -m convoy.agents.cli``: the ``convoy`` command without the console script."""

import sys

from convoy.agents.cli.main import main

sys.exit(main())
