"""`energyjax.io`: strict JSON in its two encodings, atomic writes, the inputs' digest."""

import json
import math
import os

import numpy as np
import pytest

from energyjax import io


def _strict(text):
    def refuse(token):
        raise ValueError(f"not strict JSON: {token}")

    return json.loads(text, parse_constant=refuse)


def test_results_write_nonfinite_floats_as_null_and_checkpoints_tag_them(tmp_path):
    obj = {"settling": math.inf, "reaching": np.float64("nan"), "low": -math.inf,
           "x": np.arange(2.0), "pair": (1, 2.5), 3: "three"}
    path = tmp_path / "sub" / "r.json"
    io.write_json(path, obj)  # the folder is made
    assert _strict(path.read_text()) == {"settling": None, "reaching": None, "low": None,
                                         "x": [0.0, 1.0], "pair": [1, 2.5], "3": "three"}
    back = io.decode_floats(_strict(io.dumps(obj, encode=io.encode_floats)))
    assert back["settling"] == math.inf and back["low"] == -math.inf
    assert math.isnan(back["reaching"]) and back["x"] == [0.0, 1.0]
    # a dict that is not a tag stays a dict
    assert io.decode_floats({"float": "pi"}) == {"float": "pi"}


def test_an_atomic_write_that_fails_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "metrics.json"
    io.write_text(path, "old\n")
    with pytest.raises(RuntimeError):
        with io.atomic_file(path) as f:
            f.write("half of the new")
            raise RuntimeError("killed")
    assert path.read_text() == "old\n"
    assert os.listdir(tmp_path) == ["metrics.json"]
    with io.atomic_file(path, "wb") as f:
        f.write(b"new")
    assert path.read_bytes() == b"new" and os.stat(path).st_mode & 0o777 == 0o644
    with pytest.raises(ValueError, match="mode must be 'w' or 'wb'"):
        with io.atomic_file(path, "a"):
            pass


def test_the_inputs_digest_is_stable_and_tells_inputs_apart():
    tree = {"x0": np.arange(3.0), "k": np.array([1, 2], np.int32)}
    static = {"name": "rlc", "n": 3}
    # the digest that chunk stores written so far hold: a change here breaks their resume
    assert io.tree_digest(tree, static) == (
        "3d4599e9014d45bc458d66bafbedb7d8262aa2c8ad77cb5d5f4046050ea34596")
    others = [
        ({"x0": np.arange(3.0) + 1e-16 * np.arange(3.0) + [0, 0, 1e-12], "k": tree["k"]},
         static),
        ({"x0": np.arange(3.0, dtype=np.float32), "k": tree["k"]}, static),
        ({"y0": tree["x0"], "k": tree["k"]}, static),
        (tree, {"name": "rlc", "n": 4}),
    ]
    digests = {io.tree_digest(t, s) for t, s in others}
    assert len(digests) == len(others) and io.tree_digest(tree, static) not in digests
