"""``python -m sb3_damsgrad``: the ``sb3-damsgrad`` command."""

import sys

from sb3_damsgrad.experiments.cli import main

sys.exit(main())
