"""The paper's experiments and the RL benchmark behind ``sb3-damsgrad`` (the ``[experiments]`` extra)."""
