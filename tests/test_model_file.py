"""The model file: every built-in round-trips exactly; units convert; malformed files fail with a named key."""

import math
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from calib.errors import CalibError
from calib.frames import transform_from_xyz_rpy
from calib.robots.chain import PRISMATIC, Chain, Joint, parameter_values, with_parameters
from calib.robots.model import LinkMass, RobotModel
from calib.robots.model_file import (
    builtin_names,
    load_model,
    model_from_table,
    model_to_toml,
    save_model,
)

BUILTINS = ("aubo_i5", "aubo_i5_paper", "abb_irb120", "ur5")
AUBO_URDF = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "aubo_i5_official" / "aubo_i5.urdf"


def reparse(model: RobotModel, name="roundtrip.toml") -> RobotModel:
    return model_from_table(tomllib.loads(model_to_toml(model)), Path(name))


def assert_same_model(a: RobotModel, b: RobotModel, frames_atol=0.0):
    assert a.chain == b.chain  # dataclass equality: exact floats
    np.testing.assert_array_equal(parameter_values(a.chain), parameter_values(b.chain))
    np.testing.assert_array_equal(a.chain.lower, b.chain.lower)
    np.testing.assert_array_equal(a.chain.upper, b.chain.upper)
    assert (a.length_unit, a.angle_unit) == (b.length_unit, b.angle_unit)
    assert a.targets.keys() == b.targets.keys()
    for k in a.targets:
        np.testing.assert_array_equal(a.targets[k], b.targets[k])
    assert a.compliance == b.compliance
    assert a.masses == b.masses
    if a.measurement_to_base is None:
        assert b.measurement_to_base is None
    else:
        # stored as a matrix, written as xyz + rpy: equal to rounding
        np.testing.assert_allclose(b.measurement_to_base, a.measurement_to_base, atol=frames_atol, rtol=0)


def assert_same_to_one_ulp(a: RobotModel, b: RobotModel):
    """Values written from SI in mm or deg: ``v / f * f`` may differ from ``v`` in the last bit."""
    assert a.chain.joint_names == b.chain.joint_names
    assert [(j.kind, j.sign) for j in a.chain.joints] == [(j.kind, j.sign) for j in b.chain.joints]
    for x, y in ((parameter_values(a.chain), parameter_values(b.chain)), (a.chain.lower, b.chain.lower),
                 (a.chain.upper, b.chain.upper)):
        np.testing.assert_allclose(y, x, rtol=5e-16, atol=0)
    for k in a.targets:
        np.testing.assert_allclose(b.targets[k], a.targets[k], rtol=5e-16, atol=0)
    assert a.compliance == b.compliance


def test_builtins_present():
    assert set(BUILTINS) <= set(builtin_names())


@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_round_trip(name):
    model = load_model(name)
    assert model.chain.dof == 6
    assert_same_model(model, reparse(model))


@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_round_trip_with_frames_targets_compliance(name, tmp_path):
    rng = np.random.default_rng(5)
    model = load_model(name)
    p = parameter_values(model.chain)
    p = p + rng.normal(scale=1e-3, size=p.shape)  # a "calibrated" chain: every value a full-precision float
    T = transform_from_xyz_rpy(rng.uniform(-2, 2, 3), rng.uniform(-3, 3, 3))
    model = replace(model, chain=with_parameters(model.chain, p), measurement_to_base=T,
                    targets={"t1": rng.normal(scale=0.1, size=3), "SMR 2": rng.normal(scale=0.1, size=6)},
                    compliance={model.chain.joints[1].name: 1.234e-6, model.chain.joints[2].name: 3.3e-7})
    back = reparse(model)
    assert_same_to_one_ulp(model, back)  # SI values written in mm / deg
    np.testing.assert_allclose(back.measurement_to_base, T, atol=1e-14, rtol=0)
    # once read, a model round-trips exactly (what a calibration writes is what is read back)
    assert_same_model(back, reparse(back), frames_atol=1e-14)
    # and through a file on disk
    path = tmp_path / f"{name}_calibrated.toml"
    save_model(back, path)
    from_disk = load_model(path)
    assert_same_model(back, from_disk, frames_atol=1e-14)
    assert from_disk.chain.source == str(path)
    assert "SMR 2" in from_disk.targets  # a target name that is not a bare TOML key


@pytest.mark.parametrize("convention", ["mdh", "dh"])
@pytest.mark.parametrize("length, angle", [("m", "rad"), ("mm", "deg"), ("m", "deg"), ("mm", "rad")])
def test_random_model_round_trip(length, angle, convention):
    rng = np.random.default_rng(11)
    joints = []
    for i in range(7):
        kind = PRISMATIC if i == 2 else "revolute"
        lo = float(rng.uniform(-3, -0.1))
        joints.append(Joint(name=f"axis{i}", kind=kind, alpha=float(rng.uniform(-3, 3)), a=float(rng.normal()),
                            d=float(rng.normal()), theta=float(rng.uniform(-3, 3)), beta=float(rng.normal(0, 0.01)),
                            sign=int(rng.choice([-1, 1])), lower=lo, upper=float(rng.uniform(0.1, 3)) if i else math.inf))
    chain = Chain(name="random", convention=convention, joints=tuple(joints),
                  flange=tuple(rng.normal(scale=0.1, size=3)) + tuple(rng.uniform(-1.5, 1.5, 3)))
    model = RobotModel(chain=chain, length_unit=length, angle_unit=angle,
                       targets={"a": rng.normal(size=3)}, compliance={"axis1": 2e-6},
                       masses={"axis3": LinkMass(2.5, tuple(rng.normal(size=3)))})
    back = reparse(model)
    if (length, angle) == ("m", "rad"):
        assert_same_model(model, back)  # SI in SI: exact
    else:
        assert_same_to_one_ulp(model, back)
    assert_same_model(back, reparse(back))
    assert math.isinf(back.chain.joints[0].upper)
    # rpy kept as written (not renormalised through a matrix)
    odd = replace(model, chain=replace(chain, flange=(0.0, 0.0, 0.0, 3.0, 2.0, -3.5)))
    assert reparse(odd).chain.flange == pytest.approx(odd.chain.flange, rel=5e-16, abs=0)


def test_urdf_convention_round_trip():
    if not AUBO_URDF.is_file():
        pytest.skip(f"AUBO URDF not found at {AUBO_URDF} (shared datasets folder missing)")
    text = f"""
urdf = "{AUBO_URDF}"
base_link = "base_link"
tip_link = "wrist3_Link"
joints = ["shoulder_joint", "upperArm_joint", "foreArm_joint", "wrist1_joint", "wrist2_joint", "wrist3_joint"]
"""
    model = model_from_table(tomllib.loads(text), Path("aubo_urdf.toml"))
    assert model.chain.convention == "urdf" and model.urdf is not None
    rng = np.random.default_rng(3)
    p = parameter_values(model.chain)
    model = model.with_chain(with_parameters(model.chain, p + rng.normal(scale=1e-3, size=p.shape)))
    back = reparse(model)
    assert back.urdf is None  # written as a self-contained table of calibrated placements
    assert back.chain.convention == "urdf"
    # AUBO's placements have |pitch| slightly above pi/2 once perturbed: the rpy must be kept as they are
    assert_same_to_one_ulp(model, back)
    for a, b in zip(model.chain.joints, back.chain.joints):
        np.testing.assert_allclose(b.axis, a.axis, rtol=5e-16, atol=0)
    assert_same_model(back, reparse(back))


# --- units ----------------------------------------------------------------------------------------------------------

SI_TEXT = """
name = "two"
convention = "mdh"
[units]
length = "m"
angle = "rad"
[[joints]]
name = "j1"
alpha = 0.5
a = 0.1
d = 0.25
theta = -1.2
beta = 0.01
lower = -3.0
upper = 3.0
[[joints]]
name = "j2"
type = "prismatic"
alpha = 1.5707963267948966
a = -0.2
d = 0.0
theta = 0.3
sign = -1
lower = 0.0
upper = 0.4
mass = 3.0
com = [0.1, 0.0, -0.02]
[flange]
xyz = [0.01, 0.02, 0.3]
rpy = [0.1, -0.2, 0.3]
[frames]
measurement_to_base = { xyz = [1.0, 2.0, 0.5], rpy = [0.0, 0.0, 1.0] }
[targets]
smr = [0.0, 0.0, 0.05]
tool = [0.01, 0.0, 0.1, 0.0, 0.5, 0.0]
[compliance]
j1 = 1e-6
"""


def _mm_deg_text():
    r = 180.0 / math.pi
    return f"""
name = "two"
convention = "mdh"
[units]
length = "mm"
angle = "deg"
[[joints]]
name = "j1"
alpha = {0.5 * r!r}
a = 100.0
d = 250.0
theta = {-1.2 * r!r}
beta = {0.01 * r!r}
lower = {-3.0 * r!r}
upper = {3.0 * r!r}
[[joints]]
name = "j2"
type = "prismatic"
alpha = 90.0
a = -200.0
d = 0.0
theta = {0.3 * r!r}
sign = -1
lower = 0.0
upper = 400.0
mass = 3.0
com = [100.0, 0.0, -20.0]
[flange]
xyz = [10.0, 20.0, 300.0]
rpy = [{0.1 * r!r}, {-0.2 * r!r}, {0.3 * r!r}]
[frames]
measurement_to_base = {{ xyz = [1000.0, 2000.0, 500.0], rpy = [0.0, 0.0, {1.0 * r!r}] }}
[targets]
smr = [0.0, 0.0, 50.0]
tool = [10.0, 0.0, 100.0, 0.0, {0.5 * r!r}, 0.0]
[compliance]
j1 = 1e-6
"""


def test_units_mm_deg_equal_m_rad():
    si = model_from_table(tomllib.loads(SI_TEXT), Path("si.toml"))
    mm = model_from_table(tomllib.loads(_mm_deg_text()), Path("mm.toml"))
    assert (si.length_unit, si.angle_unit, mm.length_unit, mm.angle_unit) == ("m", "rad", "mm", "deg")
    np.testing.assert_allclose(parameter_values(mm.chain), parameter_values(si.chain), atol=1e-12, rtol=0)
    np.testing.assert_allclose(mm.chain.lower, si.chain.lower, atol=1e-12, rtol=0)
    np.testing.assert_allclose(mm.chain.upper, si.chain.upper, atol=1e-12, rtol=0)
    assert [j.kind for j in mm.chain.joints] == [j.kind for j in si.chain.joints] == ["revolute", "prismatic"]
    assert [j.sign for j in mm.chain.joints] == [1, -1]
    np.testing.assert_allclose(mm.measurement_to_base, si.measurement_to_base, atol=1e-12, rtol=0)
    for k in ("smr", "tool"):
        np.testing.assert_allclose(mm.targets[k], si.targets[k], atol=1e-12, rtol=0)
    assert mm.compliance == si.compliance == {"j1": 1e-6}
    np.testing.assert_allclose(mm.masses["j2"].com, si.masses["j2"].com, atol=1e-12)
    assert mm.masses["j2"].mass == si.masses["j2"].mass == 3.0
    # SI values as written
    j2 = si.chain.joints[1]
    assert (j2.a, j2.upper, j2.theta) == (-0.2, 0.4, 0.3)
    np.testing.assert_allclose(mm.chain.joints[1].upper, 0.4, atol=1e-15)  # prismatic limits are lengths
    np.testing.assert_allclose(mm.chain.joints[0].upper, 3.0, atol=1e-15)  # revolute limits are angles


def test_unit_change_on_write():
    si = model_from_table(tomllib.loads(SI_TEXT), Path("si.toml"))
    as_mm = replace(si, length_unit="mm", angle_unit="deg")
    text = model_to_toml(as_mm)
    assert 'length = "mm"' in text and 'angle = "deg"' in text
    back = model_from_table(tomllib.loads(text), Path("x.toml"))
    np.testing.assert_allclose(parameter_values(back.chain), parameter_values(si.chain), atol=1e-12, rtol=0)
    assert tomllib.loads(text)["joints"][1]["upper"] == pytest.approx(400.0, abs=1e-9)


def test_default_units_are_mm_deg():
    ur5 = Path(__file__).resolve().parents[1] / "calib/robots/models/ur5.toml"
    text = ur5.read_text()
    assert '[units]\nlength = "mm"\nangle = "deg"\n' in text
    model = model_from_table(tomllib.loads(text.replace('[units]\nlength = "mm"\nangle = "deg"\n', "")), Path("d.toml"))
    assert (model.length_unit, model.angle_unit) == ("mm", "deg")
    assert model.chain.joints[1].a == pytest.approx(-0.425, abs=1e-15)
    assert model.chain.joints[0].alpha == pytest.approx(math.radians(90.0), abs=1e-15)


def test_a_robot_of_implausible_size_is_refused_naming_the_units():
    # SI values without [units] read as mm: a robot 1 mm across, refused with the reason (a unit mistake)
    with pytest.raises(CalibError, match=r"reaches 1.25\d* mm.*no length unit: mm is assumed"):
        model_from_table(tomllib.loads(SI_TEXT.replace('length = "m"\nangle = "rad"\n', "")), Path("d.toml"))


# --- errors ---------------------------------------------------------------------------------------------------------

def _write(tmp_path, text, name="bad.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _expect_error(tmp_path, text, key):
    path = _write(tmp_path, text)
    with pytest.raises(CalibError) as info:
        load_model(path)
    msg = str(info.value)
    assert str(path) in msg, msg
    assert key in msg, msg
    return msg


def test_error_unknown_convention(tmp_path):
    _expect_error(tmp_path, SI_TEXT.replace('convention = "mdh"', 'convention = "hayati"'), "convention")


def test_error_missing_convention(tmp_path):
    _expect_error(tmp_path, SI_TEXT.replace('convention = "mdh"', ""), "convention")


def test_error_missing_key(tmp_path):
    msg = _expect_error(tmp_path, SI_TEXT.replace("a = 0.1\n", "", 1), "'a'")
    assert "#1" in msg  # names the joint table too


def test_error_missing_joint_name(tmp_path):
    _expect_error(tmp_path, SI_TEXT.replace('name = "j1"\n', "", 1), "name")


def test_error_non_numeric_value(tmp_path):
    _expect_error(tmp_path, SI_TEXT.replace("d = 0.25", 'd = "0.25"'), "#1 d: expected a number")
    # a TOML value as TOML writes it (sweep 15B: "got True")
    _expect_error(tmp_path, SI_TEXT.replace("theta = -1.2", "theta = true"), "theta: expected a number, got true")
    _expect_error(tmp_path, SI_TEXT.replace("xyz = [0.01, 0.02, 0.3]", 'xyz = [0.01, "x", 0.3]'), "xyz")


def test_error_lower_not_below_upper(tmp_path):
    msg = _expect_error(tmp_path, SI_TEXT.replace("lower = -3.0", "lower = 3.0"), "lower")
    assert "#1" in msg
    _expect_error(tmp_path, SI_TEXT.replace("lower = -3.0", "lower = 3.5"), "lower")


@pytest.mark.parametrize("key, old, new", [
    ("length", 'length = "m"', 'length = "inch"'),
    ("angle", 'angle = "rad"', 'angle = "grad"'),
])
def test_error_unknown_unit(tmp_path, key, old, new):
    msg = _expect_error(tmp_path, SI_TEXT.replace(old, new), key)
    assert "[units]" in msg


def test_error_bad_sign_and_type(tmp_path):
    _expect_error(tmp_path, SI_TEXT.replace("sign = -1", "sign = 2"), "sign")
    _expect_error(tmp_path, SI_TEXT.replace('type = "prismatic"', 'type = "spherical"'), "type")


def test_error_unknown_compliance_joint(tmp_path):
    _expect_error(tmp_path, SI_TEXT.replace("j1 = 1e-6", "j9 = 1e-6"), "j9")


def test_error_unparsable_toml(tmp_path):
    _expect_error(tmp_path, SI_TEXT + "\nthis is not toml\n", "not valid TOML")


def test_error_unknown_model_name():
    with pytest.raises(CalibError) as info:
        load_model("no_such_robot")
    assert "no_such_robot" in str(info.value)


def test_a_bare_urdf_is_refused_with_the_model_file_that_would_name_its_chain(tmp_path):
    from calib.errors import InputError
    from calib.robots.model_file import load_model
    from calib.robots.urdf import model_to_urdf

    (tmp_path / "arm.urdf").write_text(model_to_urdf(load_model("aubo_i5"), measurement_frame=False))
    with pytest.raises(InputError, match=r'urdf = "arm.urdf", base_link, tip_link and joints'):
        load_model(tmp_path / "arm.urdf")
    (tmp_path / "arm.toml").write_text('urdf = "arm.urdf"\nbase_link = "base_link"\ntip_link = "flange"\n'
                                       'joints = ["j1", "j2", "j3", "j4", "j5", "j6"]\n')
    assert load_model(tmp_path / "arm.toml").chain.joint_names == ["j1", "j2", "j3", "j4", "j5", "j6"]


def test_a_cell_toml_given_as_the_model_is_named(tmp_path):
    # sweep 12B: [robot] model = "cell.toml" gave "unknown key 'robot'"
    cell = Path(__file__).resolve().parents[1] / "data" / "aubo_i5" / "cell.toml"
    with pytest.raises(CalibError, match="a cell.toml .*not a robot model file"):
        load_model(str(cell))
