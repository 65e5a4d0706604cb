"""``python -m sb3_damsgrad.zoo``: write ``hyperparams/`` again from the installed rl_zoo3."""

import sys

from sb3_damsgrad.extras import MissingExtraError, exit_missing_extra, import_with_extra

try:
    hyperparams = import_with_extra("sb3_damsgrad.zoo.hyperparams", "python -m sb3_damsgrad.zoo", default_extra="zoo")
except MissingExtraError as error:
    exit_missing_extra(error)
sys.exit(hyperparams.main())
