"""Strict JSON text for the command line's ``--json`` output.

Python's ``json`` writes ``NaN`` and ``Infinity``, which are not JSON (RFC 8259) and which
``jq``, JavaScript and most other parsers refuse. A figure that does not exist (a held-out
error of a model whose fit failed, an uncertainty that is not determined) is written as
``null`` instead; numpy scalars and arrays, paths and sets become their JSON equivalents.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np


def _strict(value: Any) -> Any:
    if isinstance(value, float | np.floating):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, Mapping):
        return {str(k): _strict(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return _strict(value.tolist())
    if isinstance(value, list | tuple):
        return [_strict(v) for v in value]
    if isinstance(value, set | frozenset):
        return [_strict(v) for v in sorted(value)]
    if isinstance(value, Path):
        return str(value)
    return value


def json_text(value: Any, **kwargs: Any) -> str:
    """``json.dumps`` of ``value`` with non-finite numbers as null (``kwargs``: indent ...).

    Raises:
        TypeError: a value JSON has no form for.
    """
    return json.dumps(_strict(value), allow_nan=False, **kwargs)


__all__ = ["json_text"]
