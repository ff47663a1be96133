"""result.json's values checked before `calib report` reads them (sweep 31A): a value calib identify never
writes is a one-line error naming the file, the key path and the problem (exit 2, nothing written), never a
report of the edited value; every result.json calib identify writes passes."""

import json
import re
import shutil

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from calib.cli import main
from calib.errors import InputError
from calib.result import result_from_json
from calib.virtual_cell import simulate_set
from tests.real_sets import dataset
from tests.test_report import DELETE, set_json_value


@pytest.fixture(scope="module")
def cal(tmp_path_factory):
    base = tmp_path_factory.mktemp("checks")
    simulate_set("aubo_i5", base / "set", 30, 10, seed=3)
    assert main(["identify", str(base / "set"), "--out", str(base / "cal"), "--quiet"]) == 0
    return base / "cal"


def _set(keys, value):
    """An edit of result.json's text: the value at the path ``keys`` replaced (or deleted: ``DELETE``)."""
    def edit(text: str) -> str:
        d = json.loads(text)
        set_json_value(d, keys, value)
        return json.dumps(d)
    return edit


def _name_of_row_4(text: str) -> str:
    d = json.loads(text)
    d["parameters"][5]["name"] = d["parameters"][4]["name"]
    return json.dumps(d)


CASES = {  # id: (edit of the text, what the one line says)
    # silently printed as edited (exit 0) before
    "estimate a text": (_set(["parameters", 5, "estimate"], "89.9"),
                        "result.json: parameters[5].estimate: expected a number, got '89.9'"),
    "std negative": (_set(["parameters", 5, "std"], -0.5), "result.json: parameters[5].std: expected a number >= 0"),
    "unit unknown": (_set(["parameters", 5, "unit"], "furlong"), "result.json: parameters[5].unit: 'furlong' is not"),
    "status unknown": (_set(["parameters", 5, "status"], "guessed"),
                       "result.json: parameters[5].status: 'guessed' is not"),
    "name unknown": (_set(["parameters", 5, "name"], "j9.alpha"),
                     "result.json: parameters[5].name: 'j9.alpha' is not a parameter of"),
    "name twice": (_name_of_row_4, "result.json: parameters[5].name: 'j1.beta' is the name of parameters[4] too"),
    "row key unknown": (_set(["parameters", 5, "meen"], 1.0),
                        "result.json: parameters[5]: unknown key 'meen'"),
    "parameters empty": (_set(["parameters"], []), "result.json: parameters: expected at least 1"),
    "parameters an object": (_set(["parameters"], {}), "result.json: parameters: expected a list, got an object"),
    "dof negative": (_set(["robot", "dof"], -1), "result.json: robot.dof: expected a whole number >= 1, got -1"),
    "sigma negative": (_set(["instrument", "sigma_mm"], -1.0),
                       "result.json: instrument.sigma_mm: expected a number > 0"),
    "poses negative": (_set(["counts", "calibration_poses"], -4),
                       "result.json: counts.calibration_poses: expected a whole number >= 0, got -4"),
    "condition number below 1": (_set(["identifiability", "condition_number"], -3.0),
                                 "result.json: identifiability.condition_number: expected a number >= 1"),
    "rho beyond 1": (_set(["identifiability", "correlated", 0, "rho"], 5.0),
                     "result.json: identifiability.correlated[0].rho: expected a number from -1 to 1, got 5.0"),
    "level of another fit": (_set(["level"], "registration"), "result.json: level: 'registration', but parameters["),
    "estimate not the model's": (_set(["parameters", 5, "estimate"], lambda v: v + 0.5),
                                 "result.json: parameters: j2.alpha ("),
    "a key twice": (lambda t: t.rstrip()[:-1] + ', "status": "failed"}',
                    "result.json: not valid JSON: key 'status' twice"),
    # exit 2 naming a Python exception before
    "estimate null": (_set(["parameters", 5, "estimate"], None),
                      "result.json: parameters[5].estimate: expected a number, got null"),
    "timing a text": (_set(["timing"], "fast"), "result.json: timing: expected an object, got 'fast'"),
    "correlation a text": (_set(["correlation"], "x"), "result.json: correlation: expected an object, got 'x'"),
    "outliers a text": (_set(["outliers"], "x"), "result.json: outliers: expected a list, got 'x'"),
    "outlier row short": (_set(["outliers"], [{"pose": 1}]), "result.json: outliers[0].pose: expected a text, got 1"),
    "unidentifiable a text": (_set(["identifiability", "unidentifiable"], "x"),
                              "result.json: identifiability.unidentifiable: expected a list, got 'x'"),
    "correlation matrix short": (_set(["correlation", "matrix"], lambda m: m[:2]),
                                 "result.json: correlation.matrix: 2 rows for its 33 names"),
    "level deleted": (_set(["level"], DELETE), "result.json: missing key 'level'"),
    "name deleted": (_set(["parameters", 0, "name"], DELETE), "result.json: parameters[0]: missing key 'name'"),
}


@pytest.mark.parametrize("edit, words", CASES.values(), ids=CASES.keys())
def test_a_value_calib_identify_never_writes_is_one_line_naming_its_key(cal, tmp_path, capsys, edit, words):
    folder = tmp_path / "cal"
    shutil.copytree(cal, folder)
    path = folder / "result.json"
    path.write_text(edit(path.read_text()))
    before = {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()}
    assert main(["report", str(folder)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and words in err, err
    assert not re.search(r"\w+(Error|Exception)\b", err), err  # the problem in words, not a Python exception
    assert {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()} == before  # nothing written


def _identify(base, name, set_name, *args):
    """calib identify of the set ``base / set_name`` into ``base / name`` (a failed fit's folder as well)."""
    out = base / name
    main(["identify", str(base / set_name), "--out", str(out), "--quiet", *args])  # 3: the fit failed
    assert (out / "result.json").is_file(), name
    return out


@pytest.fixture(scope="module")
def real_outputs(tmp_path_factory, cal):
    """Identification folders as calib identify writes them: levels, a validation refit, no validation rows, a
    failed 6-DoF UR5 fit (when its dataset is present)."""
    base = tmp_path_factory.mktemp("real")
    simulate_set("aubo_i5", base / "s", 30, 10, seed=1)
    simulate_set("aubo_i5", base / "sc", 40, 10, seed=2, compliance=True)
    simulate_set("aubo_i5", base / "sr", 30, 10, seed=4, samples=2)
    with open(base / "sr" / "cell.toml", "a") as f:
        f.write('\n[validation]\nframe = "refit"\ntargets = "refit"\n')
    simulate_set("aubo_i5", base / "s0", 30, 0, seed=5)
    outs = [cal, _identify(base, "reg", "s", "--level", "registration"),
            _identify(base, "comp", "sc", "--level", "compliance"), _identify(base, "refit", "sr"),
            _identify(base, "noval", "s0")]
    try:
        dataset("ur5_leica_tuwien")
    except pytest.skip.Exception:
        return outs
    from tests.real_sets import ur5_set

    ur5_set(base / "ur5")
    return outs + [_identify(base, "o_ur5_offsets", "ur5", "--level", "offsets")]


def test_calib_report_rebuilds_every_real_output(real_outputs, tmp_path):
    for folder in real_outputs:
        copy = tmp_path / folder.name
        shutil.copytree(folder, copy)
        assert main(["report", str(copy)]) == 0, folder.name
        assert (copy / "report.md").read_text() == (folder / "report.md").read_text(), folder.name


def _paths(value, prefix=()):
    """Every key path of a JSON value (into objects and lists)."""
    yield prefix
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for k, v in items:
        yield from _paths(v, prefix + (k,))


JSON_VALUES = st.recursive(st.none() | st.booleans() | st.integers(-10 ** 6, 10 ** 6) | st.text(max_size=8)
                           | st.floats(allow_nan=False, allow_infinity=False),
                           lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner,
                                                                                        max_size=3), max_leaves=6)


@settings(suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                 HealthCheck.function_scoped_fixture], deadline=None)
@given(data=st.data())
def test_a_mutated_result_json_reads_or_is_the_projects_one_line_error(cal, data):
    text = (cal / "result.json").read_text()
    d = json.loads(text)
    paths = [p for p in _paths(d) if p]
    for _ in range(data.draw(st.integers(1, 3))):
        keys = data.draw(st.sampled_from(paths))
        inner = d
        try:
            for k in keys[:-1]:
                inner = inner[k]
            if data.draw(st.booleans()) and isinstance(inner, dict):
                del inner[keys[-1]]
            else:
                inner[keys[-1]] = data.draw(JSON_VALUES)
        except (KeyError, IndexError, TypeError):
            continue  # an earlier mutation removed the path
    try:
        result_from_json(d, "result.json")
    except InputError as exc:
        assert "\n" not in str(exc) and str(exc).startswith("result.json: "), str(exc)
