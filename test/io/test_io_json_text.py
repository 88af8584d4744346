"""--json output is strict JSON: non-finite figures are null, numpy values plain."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from calib_ros.io.json_text import json_text


def _refuse(token: str) -> None:
    raise AssertionError(f"{token} is not JSON")


def test_non_finite_numbers_become_null_and_numpy_values_plain() -> None:
    value = {"held_out_px": {"plumb_bob": 0.19, "equidistant": float("nan")},
             "sigma": np.float64(np.inf), "n": np.int64(3), "ok": np.bool_(True),
             "K": np.eye(2), "path": Path("/tmp/x"), "ids": {2, 1},
             "nested": [(-np.inf, 1.5)]}
    text = json_text(value, indent=1)
    back = json.loads(text, parse_constant=_refuse)
    assert back == {"held_out_px": {"plumb_bob": 0.19, "equidistant": None}, "sigma": None,
                    "n": 3, "ok": True, "K": [[1.0, 0.0], [0.0, 1.0]], "path": "/tmp/x",
                    "ids": [1, 2], "nested": [[None, 1.5]]}


def test_a_value_json_cannot_hold_is_refused() -> None:
    with pytest.raises(TypeError):
        json_text({"x": object()})
