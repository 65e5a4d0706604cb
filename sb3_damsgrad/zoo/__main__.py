"""``python -m sb3_damsgrad.zoo``: write ``hyperparams/`` again from the installed rl_zoo3."""

import sys

from sb3_damsgrad.zoo.hyperparams import main

sys.exit(main())
