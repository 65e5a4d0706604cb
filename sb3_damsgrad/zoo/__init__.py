"""RL Zoo glue (the ``[zoo]`` extra): the YAMLs of ``hyperparams/`` and Optuna tuning of the optimizer."""
