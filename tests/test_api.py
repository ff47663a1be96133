"""The public API (calib/__init__.py) as a user calls it: calib's own errors for wrong arguments (sweep 6)."""

import numpy as np
import pytest

import calib
from calib.cli import main
from calib.errors import InputError
from calib.virtual_cell import simulate_set


@pytest.fixture(scope="module")
def identified(tmp_path_factory):
    base = tmp_path_factory.mktemp("api")
    simulate_set("ur5", base / "s", 20, 5, 0)
    assert main(["identify", str(base / "s"), "--out", str(base / "cal"), "--quiet"]) == 0
    return base


def test_read_result_takes_the_folder_or_its_result_json_and_loads_the_model(identified):
    # result.json's path was read as a folder ("result.json/result.json: missing file"); .model was None
    for path in (identified / "cal", identified / "cal" / "result.json"):
        r = calib.read_result(path)
        assert r.model is not None and r.model.chain.name == "ur5" and r.validation.after.n == 15


def test_predict_checks_its_joint_values(identified):
    model = calib.read_result(identified / "cal").model
    mset = calib.load_set(identified / "s")
    xyz = calib.predict(model, mset.validation.q, mset.validation.target)
    assert np.sqrt(np.mean(np.sum((xyz - mset.validation.xyz) ** 2, axis=1))) < 1e-4  # m: the calibrated model
    with pytest.raises(InputError, match=r"shape \(1, 5\), expected \(n, 6\)"):
        calib.predict(model, np.zeros((1, 5)), "T1")
    with pytest.raises(InputError, match="row 0 holds a value that is not finite"):
        calib.predict(model, np.full((1, 6), np.nan), "T1")
    with pytest.raises(InputError, match="row 0, joint j1: 100 .* outside its limits"):
        calib.predict(model, np.array([[100.0, 0, 0, 0, 0, 0]]), "T1")
    with pytest.raises(InputError, match="2 names for 1 rows"):  # sweep 9: numpy's broadcast error
        calib.predict(model, np.zeros((1, 6)), ["T1", "T1"])
