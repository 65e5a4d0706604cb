"""The package's version, read by ``pyproject.toml`` and by ``sb3_damsgrad.__version__``."""

__version__ = "0.1.0"
