import json
import math

import numpy as np
import pytest

from crowdpilot.data.files import finite_or_null, standard_json


def test_standard_json_writes_no_value_for_infinity_and_nan():
    obj = {"a": math.inf, "b": [-math.inf, 1.5, (float("nan"), 2)], "c": {"d": np.float64("inf")}, "e": "inf"}
    text = standard_json(obj, sort_keys=True)
    assert "Infinity" not in text and "NaN" not in text
    assert json.loads(text, parse_constant=lambda t: pytest.fail(t)) == {
        "a": None, "b": [None, 1.5, [None, 2]], "c": {"d": None}, "e": "inf"}
    assert finite_or_null(obj)["b"][1] == 1.5 and obj["a"] == math.inf  # the input is left as it was


def test_standard_json_refuses_what_json_cannot_hold_rather_than_guess():
    with pytest.raises(TypeError):
        standard_json({"x": np.float32(1.0)})  # not a float: no silent conversion
