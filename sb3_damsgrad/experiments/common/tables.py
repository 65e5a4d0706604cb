"""The markdown tables of the experiments' reports."""

from __future__ import annotations

import math
from typing import Any

import pandas as pd

__all__ = ["markdown_table"]


def _cell(value: Any, float_format: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if isinstance(value, float):
        return "inf" if math.isinf(value) and value > 0 else float_format.format(value)
    return str(value)


def markdown_table(frame: pd.DataFrame, float_format: str = "{:.4g}") -> str:
    """A GitHub-flavoured markdown table of a data frame (pandas' own needs ``tabulate``).

    A missing value (``None`` or NaN) is an empty cell; a table without rows says so.

    :param frame: the table; its index is not written
    :param float_format: format of float cells
    """
    if frame.empty:
        return "(no rows)\n"
    header = "| " + " | ".join(str(column) for column in frame.columns) + " |"
    rule = "|" + "---|" * len(frame.columns)
    rows = ["| " + " | ".join(_cell(value, float_format) for value in row) + " |" for row in frame.itertuples(index=False)]
    return "\n".join([header, rule, *rows]) + "\n"
