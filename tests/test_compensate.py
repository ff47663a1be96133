"""Compensation (calib.compensate, ``calib compensate``) on virtual cells, where the true robot is known.

The headline test: a virtual AUBO-i5 (seeded) is calibrated from a simulated set; Cartesian targets are
compensated on the calibrated model and the joint commands are executed on the TRUE robot. The targets are
points the true TCP can reach, stated in the measurement (tracker) frame and handed to the calibrated model
in its own base frame through its ``measurement_to_base`` (the calibrated base differs from the true base by
what it absorbed of joint 1): ``target_base = inv(T_mb_cal) @ target_measurement``. Errors are compared in the
measurement frame, where both robots live.
"""

from dataclasses import replace
from pathlib import Path

import re

import numpy as np
import pytest

from calib.workflows.identify import calibrate
from calib.cli import main
from calib.pose_lists import CartesianTargets, read_cartesian_targets
from calib.robots.model_file import nominal_for
from calib.robots.predict import tcp_transform
from calib.workflows.compensate import compensate
from calib.errors import InputError, ReachError
from calib.frames import apply_transform, invert_transform, make_transform, rpy_to_matrix, so3_log
from calib.measurements import load_set
from calib.robots.branches import flags
from calib.robots.chain import parameter_names, parameter_values, with_parameters
from calib.robots.kinematics import fk
from calib.robots.model_file import load_model, save_model
from calib.robots.predict import effective_joints, predict_positions, target_transforms
from calib.virtual_cell import random_poses, simulate_set

N_TARGETS = 25
DEG = np.pi / 180


@pytest.fixture(scope="module")
def virtual(tmp_path_factory):
    """(cell, calibrated model, nominal model, true joints (n, dof), targets in the measurement frame (n, 3) m)."""
    folder = tmp_path_factory.mktemp("compensate") / "set"
    cell = simulate_set("aubo_i5", folder, 40, 0, seed=2024, preset="aubo_i5_paper")
    cal = calibrate(load_set(folder), level="geometric")
    q_true = random_poses(cell, N_TARGETS, np.random.default_rng(99))
    p_meas = predict_positions(cell.truth, q_true, ["T1"] * N_TARGETS)
    return cell, cal.model, nominal_for(cal.model), q_true, p_meas


def base_targets(model, p_meas, names=None, rpy=None):
    """CartesianTargets in the model's base frame for points in the measurement frame."""
    p = apply_transform(invert_transform(model.measurement_to_base), p_meas)
    names = names or [f"P{k + 1:02d}" for k in range(len(p))]
    R = np.eye(3) if rpy is None else rpy_to_matrix(rpy)
    return CartesianTargets(names, np.array([make_transform(R, x) for x in p]), rpy is None)


def true_errors_mm(cell, q, p_meas, tcp="T1"):
    return 1e3 * np.linalg.norm(predict_positions(cell.truth, q, [tcp] * len(q)) - p_meas, axis=1)


def rms(e):
    return float(np.sqrt(np.mean(np.asarray(e) ** 2)))


def test_compensated_joints_reach_targets_on_the_true_robot(virtual):
    cell, model, nominal, q_true, p_meas = virtual
    res = compensate(model, nominal, base_targets(model, p_meas))
    e_comp = true_errors_mm(cell, res.q, p_meas)
    e_nom = true_errors_mm(cell, res.q_nominal, p_meas)
    print(f"\n{N_TARGETS} targets, true TCP error: compensated joints RMS {rms(e_comp):.4f} mm (max "
          f"{e_comp.max():.4f}), nominal-IK joints RMS {rms(e_nom):.4f} mm (max {e_nom.max():.4f})")
    assert rms(e_comp) < 0.05 and e_comp.max() < 0.1  # the calibration accuracy
    assert rms(e_nom) > 0.3  # the nominal model misses by about a millimetre
    assert rms(e_comp) < rms(e_nom) / 10
    # the calibrated model predicts that it reaches the target (residual ~0), within the limits
    assert res.residual_m.max() < 1e-9
    np.testing.assert_allclose(predict_positions(model, res.q, ["T1"] * N_TARGETS), p_meas, atol=1e-9)
    assert np.all(res.q >= model.chain.lower) and np.all(res.q <= model.chain.upper)
    # the filtered targets are the nominal FK of the commands, with the calibrated TCP offset
    tool = target_transforms(model, ["T1"])[0]
    np.testing.assert_allclose(res.filtered, fk(nominal.chain, res.q) @ tool, atol=1e-12)
    # ... and a nominal controller's IK of the filtered targets reaches them (within the IK's 1e-10 m tolerance)
    back = compensate(replace(nominal, targets=model.targets), nominal,
                      CartesianTargets(res.names, res.filtered, True))
    assert np.abs(fk(nominal.chain, back.q) @ tool - res.filtered)[:, :3, 3].max() < 1e-10


def test_reference_joints_choose_the_branch(virtual):
    cell, model, nominal, q_true, p_meas = virtual
    t = base_targets(model, p_meas)
    res = compensate(model, nominal, replace(t, q_ref=q_true))
    # seeded at the true configuration, the commands stay on its branch: within a fraction of a degree of it
    assert np.abs(res.q - q_true).max() < 0.5 * DEG
    assert rms(true_errors_mm(cell, res.q, p_meas)) < 0.05


def test_orientation_targets(virtual):
    """Targets with a, b, c: the calibrated model reaches the full TCP pose; on a robot that is exactly the
    model (a perturbed UR5, DH) the commands reach the pose while the nominal IK misses."""
    cell, model, nominal, q_true, p_meas = virtual
    tool = target_transforms(model, ["T1"])[0]
    T = model.measurement_to_base @ fk(model.chain, q_true[:8]) @ tool  # reachable poses
    poses = invert_transform(model.measurement_to_base) @ T
    res = compensate(model, nominal, CartesianTargets([f"O{k}" for k in range(8)], poses, False, q_true[:8]))
    reached = fk(model.chain, res.q) @ tool
    assert np.abs(reached[:, :3, 3] - poses[:, :3, 3]).max() < 1e-9
    assert np.linalg.norm(so3_log(np.swapaxes(poses[:, :3, :3], 1, 2) @ reached[:, :3, :3]), axis=1).max() < 1e-9
    assert res.residual_rad.max() < 1e-9 and not res.position_only

    # the true robot is the "calibrated" model: compensated commands reach position and orientation exactly
    ur5 = load_model("ur5")
    rng = np.random.default_rng(5)
    p = parameter_values(ur5.chain)
    p[:-6] += rng.normal(scale=[0.05 * DEG, 0.5e-3, 0.5e-3, 0.05 * DEG, 0.0] * 6)
    true = replace(ur5, chain=with_parameters(ur5.chain, p),
                   targets={"TCP": np.array([0.01, -0.02, 0.15, 0.1, -0.2, 0.3])})
    q = rng.uniform(-2.0, 2.0, size=(6, 6))
    tool = target_transforms(true, ["TCP"])[0]
    poses = fk(true.chain, q) @ tool
    res = compensate(true, ur5, CartesianTargets(list("ABCDEF"), poses, False, q + 0.05))
    got = fk(true.chain, res.q) @ tool
    miss = fk(true.chain, res.q_nominal) @ tool
    rot = lambda A, B: np.degrees(np.linalg.norm(so3_log(np.swapaxes(A[:, :3, :3], 1, 2) @ B[:, :3, :3]), axis=1))
    assert np.abs(got - poses).max() < 1e-9
    e_pos = 1e3 * np.linalg.norm(miss[:, :3, 3] - poses[:, :3, 3], axis=1)
    print(f"\nUR5 perturbed, 6 pose targets: compensated {np.abs(got - poses)[:, :3, 3].max() * 1e3:.2e} mm, "
          f"nominal IK misses by {e_pos.mean():.3f} mm / {rot(miss, poses).mean():.4f} deg on average")
    assert e_pos.min() > 0.1 and rot(miss, poses).min() > 0.005
    # the filtered targets are the nominal FK (TCP pose) of the commands
    np.testing.assert_allclose(res.filtered, fk(ur5.chain, res.q) @ tool, atol=1e-12)


def test_compliance_is_honoured(tmp_path):
    """With joint compliance, the deflected robot (q + k tau(q)) reaches the target; ignoring it misses."""
    cell = simulate_set("aubo_i5", tmp_path / "set", 60, 0, seed=3, preset="aubo_i5_paper", compliance=True)
    q_true = random_poses(cell, 12, np.random.default_rng(4))
    p_meas = predict_positions(cell.truth, q_true, ["T1"] * len(q_true))
    nominal = load_model("aubo_i5")
    # exactly: the true model as the calibrated one
    truth = cell.truth
    t = base_targets(truth, p_meas)
    res = compensate(truth, nominal, replace(t, q_ref=q_true))
    assert true_errors_mm(cell, res.q, p_meas).max() < 1e-6 and res.residual_m.max() < 1e-9
    deflection = np.abs(effective_joints(truth, res.q) - res.q).max()
    assert deflection > 1e-5  # the correction mattered
    stiff = compensate(replace(truth, compliance={}), nominal, replace(t, q_ref=q_true))
    e_stiff = true_errors_mm(cell, stiff.q, p_meas)
    assert rms(e_stiff) > 0.05
    # from a compliance-level calibration
    model = calibrate(load_set(tmp_path / "set"), level="compliance").model
    assert model.compliance
    res = compensate(model, nominal, replace(base_targets(model, p_meas), q_ref=q_true))
    e = true_errors_mm(cell, res.q, p_meas)
    e_no = true_errors_mm(cell, compensate(replace(model, compliance={}), nominal,
                                           replace(base_targets(model, p_meas), q_ref=q_true)).q, p_meas)
    print(f"\ncompliant AUBO-i5, 12 targets: compensated RMS {rms(e):.4f} mm, without the compliance "
          f"{rms(e_no):.4f} mm, stiff true model {rms(e_stiff):.4f} mm, max deflection {np.degrees(deflection):.4f} deg")
    assert rms(e) < 0.05 and rms(e) < rms(e_no) / 3


def test_compensation_csv_quotes_names_with_line_breaks(virtual):
    # a name holding a line break was written unquoted: the file did not read back (sweep 5)
    import csv
    import io

    from calib.pose_lists import compensation_csv

    _, model, nominal, _, p_meas = virtual
    t = base_targets(model, p_meas[:2])
    res = compensate(model, nominal, CartesianTargets(["multi\nline", 'q"uote,d'], t.poses, True))
    rows = list(csv.reader(io.StringIO(compensation_csv(res, model), newline="")))
    assert [r[0] for r in rows[1:]] == ["multi\nline", 'q"uote,d'] and len({len(r) for r in rows}) == 1


def test_unreachable_target_is_named(virtual):
    _, model, nominal, _, p_meas = virtual
    t = base_targets(model, p_meas[:2])
    far = t.poses.copy()
    far[1, :3, 3] = [2.0, 0.0, 0.5]  # 2 m away: beyond the reach of an AUBO-i5 (0.9 m)
    with pytest.raises(ReachError, match="target 'FAR'"):
        compensate(model, nominal, CartesianTargets(["OK", "FAR"], far, True))


def test_tcp_and_nominal_choices(virtual, tmp_path):
    _, model, nominal, _, p_meas = virtual
    assert tcp_transform(model)[0] == "T1"
    name, T = tcp_transform(model, "T2")
    np.testing.assert_allclose(T[:3, 3], model.targets["T2"])
    assert tcp_transform(model, "flange") == ("flange", pytest.approx(np.eye(4)))
    with pytest.raises(InputError, match="--tcp 'T9'"):
        tcp_transform(model, "T9")
    with pytest.raises(InputError, match="--nominal"):
        nominal_for(replace(model, chain=replace(model.chain, name="my_robot")))
    two = tmp_path / "two.toml"
    two.write_text('name = "two"\nconvention = "dh"\n' + "".join(
        f'[[joints]]\nname = "j{k}"\nalpha = 0.0\na = 100.0\nd = 0.0\ntheta = 0.0\n' for k in (1, 2)))
    with pytest.raises(InputError, match="joints"):
        nominal_for(model, str(two))
    # same joints, another robot: another convention, or a link 10 % of the reach off, is not this nominal
    with pytest.raises(InputError, match="convention 'dh'"):
        nominal_for(model, "ur5")
    own = (Path(__file__).resolve().parents[1] / "calib/robots/models" / f"{nominal.chain.name}.toml").read_text()
    longer = tmp_path / "longer.toml"
    assert own.count("a = -408.0") == 1
    longer.write_text(own.replace("a = -408.0", "a = -608.0"))
    with pytest.raises(InputError, match=r"j3\.a differs .* by (199|200)\.\d mm"):
        nominal_for(model, str(longer))
    res = compensate(model, nominal, base_targets(model, p_meas[:3]), tcp="T2")
    np.testing.assert_allclose((fk(model.chain, res.q) @ target_transforms(model, ["T2"])[0])[:, :3, 3],
                               base_targets(model, p_meas[:3]).poses[:, :3, 3], atol=1e-9)


def test_target_file_errors(virtual, tmp_path):
    _, model, _, _, _ = virtual
    bad = tmp_path / "bad.csv"
    bad.write_text("name,x,y,z,a,b\nA,400,100,300,4,5\n")
    with pytest.raises(InputError, match="a, b, c"):
        read_cartesian_targets(bad, model)
    bad.write_text("name,x,y,z\nA,1,2,zz\n")
    with pytest.raises(InputError, match="row 2, column 'z'"):
        read_cartesian_targets(bad, model)
    bad.write_text("name,x,y,z\n,1,2,3\n")
    with pytest.raises(InputError, match="empty label"):
        read_cartesian_targets(bad, model)
    bad.write_text("name,x,y,z\nA,400,100,300\n")
    with pytest.raises(InputError, match="measurement_to_base"):
        read_cartesian_targets(bad, replace(model, measurement_to_base=None), frame="measurement")
    bad.write_text("name,x,y,z,q1,q2\nA,400,100,300,0,0\n")
    with pytest.raises(InputError, match="q1..q6"):
        read_cartesian_targets(bad, model)
    # sweep 8: columns meant as the branch or the orientation, not read, silently gave another branch or a
    # position-only solve
    for header, word in (("Shoulder,Elbow,Wrist", "'Shoulder' is not read (did you mean 'shoulder'?)"),
                         ("A,B,C", "'A' is not read (did you mean 'a'?)")):
        bad.write_text(f"name,x,y,z,{header}\nA,400,100,300,1,1,1\n")
        with pytest.raises(InputError, match=re.escape(word)):
            read_cartesian_targets(bad, model)
    bad.write_text("name,x,y,z,comment\nA,400,100,300,left of the table\n")  # a column of its own: not read, no error
    assert read_cartesian_targets(bad, model).names == ["A"]
    # sweep 20B: a target written in m under a mm model was compensated to a folded arm 0.57 mm from the base
    # origin, exit 0
    bad.write_text("name,x,y,z\nA,0.4,0,0.4\nB,0.3,0.1,0.5\n")
    with pytest.raises(InputError, match=re.escape("every target lies within 0.5916 mm of the robot's base origin, "
                                                   "inside a robot reaching")):
        read_cartesian_targets(bad, model)


def _write_targets(path, names, p_mm, abc=None, q=None):
    cols = ["name", "x", "y", "z"] + (["a", "b", "c"] if abc is not None else []) + (
        [f"q{k + 1}" for k in range(q.shape[1])] if q is not None else [])
    lines = [",".join(cols)]
    for k, n in enumerate(names):
        vals = list(p_mm[k]) + (list(abc[k]) if abc is not None else []) + (list(q[k]) if q is not None else [])
        lines.append(",".join([n] + [f"{v:.9f}" for v in vals]))
    path.write_text("\n".join(lines) + "\n")


def _read_csv(path):
    import csv

    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    return rows


def test_cli_end_to_end(virtual, tmp_path, capsys):
    cell, model, _, q_true, p_meas = virtual
    model_path = tmp_path / "model.toml"
    save_model(model, model_path)
    names = [f"P{k + 1:02d}" for k in range(N_TARGETS)]
    # base-frame targets in mm
    base = apply_transform(invert_transform(model.measurement_to_base), p_meas) * 1e3
    _write_targets(tmp_path / "targets.csv", names, base)
    out = tmp_path / "joints.csv"
    assert main(["compensate", str(model_path), str(tmp_path / "targets.csv"), "--out", str(out)]) == 0
    assert "TCP T1; 25 targets" in capsys.readouterr().out
    rows = _read_csv(out)
    assert list(rows[0]) == ["name"] + [f"q{k}" for k in range(1, 7)] + ["x_f", "y_f", "z_f", "residual_mm", "dq_max",
                                                                      "shoulder", "elbow", "wrist"]
    assert len({(r["shoulder"], r["elbow"], r["wrist"]) for r in rows}) == 1  # one branch for the whole list
    assert [r["name"] for r in rows] == names
    q = np.array([[float(r[f"q{k}"]) for k in range(1, 7)] for r in rows]) * DEG
    e = true_errors_mm(cell, q, p_meas)
    assert rms(e) < 0.05
    assert max(float(r["residual_mm"]) for r in rows) < 1e-6
    xf = np.array([[float(r[c]) for c in ("x_f", "y_f", "z_f")] for r in rows]) * 1e-3
    nominal = load_model("aubo_i5")
    np.testing.assert_allclose(xf, (fk(nominal.chain, q) @ target_transforms(model, ["T1"])[0])[:, :3, 3], atol=1e-11)

    # measurement-frame targets, reference joints, orientation columns, another TCP, explicit nominal
    tool = target_transforms(model, ["T2"])[0]
    T = model.measurement_to_base @ fk(model.chain, q_true[:5]) @ tool
    from calib.frames import matrix_to_rpy

    abc = np.array([matrix_to_rpy(R) for R in T[:, :3, :3]]) / DEG
    _write_targets(tmp_path / "t6.csv", names[:5], T[:, :3, 3] * 1e3, abc, q_true[:5] / DEG)
    out6 = tmp_path / "j6.csv"
    assert main(["compensate", str(model_path), str(tmp_path / "t6.csv"), "--out", str(out6), "--frame",
                 "measurement", "--tcp", "T2", "--nominal", "aubo_i5"]) == 0
    rows = _read_csv(out6)
    assert list(rows[0])[7:] == ["x_f", "y_f", "z_f", "a_f", "b_f", "c_f", "residual_mm", "residual_deg", "dq_max",
                                 "shoulder", "elbow", "wrist"]
    q6 = np.array([[float(r[f"q{k}"]) for k in range(1, 7)] for r in rows]) * DEG
    reached = model.measurement_to_base @ fk(model.chain, q6) @ tool
    np.testing.assert_allclose(reached[:, :3, 3], T[:, :3, 3], atol=1e-9)
    np.testing.assert_allclose(reached[:, :3, :3], T[:, :3, :3], atol=1e-9)
    fil = fk(nominal.chain, q6) @ tool
    got = np.array([[float(r[c]) for c in ("a_f", "b_f", "c_f")] for r in rows]) * DEG
    np.testing.assert_allclose(rpy_to_matrix(got), fil[:, :3, :3], atol=1e-10)

    # an unreachable target: exit 2, the target named
    _write_targets(tmp_path / "far.csv", ["HOME", "FAR"], np.vstack([base[0], [2500.0, 0.0, 300.0]]))
    assert main(["compensate", str(model_path), str(tmp_path / "far.csv"), "--out", str(tmp_path / "x.csv")]) == 2
    assert f"{tmp_path / 'far.csv'}: row 3, target 'FAR'" in capsys.readouterr().err  # the file and row named
    assert main(["compensate", str(model_path), str(tmp_path / "far.csv"), "--out", str(tmp_path / "x.csv"),
                 "--tcp", "T7"]) == 2


def test_an_option_and_the_files_columns_choosing_the_branch_are_refused_together(virtual, tmp_path, capsys):
    # the file's q1..qN (or shoulder,elbow,wrist) won and --config / --q-ref was ignored (sweep 5)
    _, model, _, q_true, p_meas = virtual
    save_model(model, tmp_path / "model.toml")
    base = apply_transform(invert_transform(model.measurement_to_base), p_meas[:2]) * 1e3
    _write_targets(tmp_path / "t.csv", ["A", "B"], base, q=np.degrees(q_true[:2]))
    for option in (["--config", "1,1,1"], ["--q-ref", "0,0,0,0,0,0"]):
        assert main(["compensate", str(tmp_path / "model.toml"), str(tmp_path / "t.csv"), "--out",
                     str(tmp_path / "c.csv"), *option]) == 2
        assert f"{option[0]} and the q1..qN columns" in capsys.readouterr().err


def test_a_nominal_whose_joint_turns_the_other_way_is_not_this_calibrations(virtual):
    # aubo_i5_paper's j3 turns the other way: it was taken, and the target blamed for a 221 deg change (sweep 5)
    _, model, _, _, _ = virtual
    with pytest.raises(InputError, match="joint j3 is revolute, sign \\+1.*sign -1.*not the nominal"):
        nominal_for(model, "aubo_i5_paper")


def test_a_target_only_the_calibrated_model_reaches_has_no_correction():
    # sweep 8: the nominal IK's failed seed was taken for its solution: "largest joint correction 362 deg"
    from calib.workflows.compensate import Compensation

    q = np.zeros((2, 6))
    q_nom = np.array([[0.01, 0, 0, 0, 0, 0], [2 * np.pi, 0, 0, 0, 0, 0.3]])
    c = Compensation(["a", "b"], q, q_nom, np.tile(np.eye(4), (2, 1, 1)), np.zeros(2), np.zeros(2), "T", np.eye(4),
                     False, np.array([True, False]))
    dq = c.corrections(np.full(6, np.pi / 180))
    assert dq[0] == pytest.approx(np.degrees(0.01)) and np.isnan(dq[1])


def _shoulder_surface(chain, q):
    """j2 (rad) where the shoulder flag of q changes sign (bisection on a grid across the singularity)."""
    grid = np.linspace(-2.5, 2.5, 201)
    side = flags(chain, np.column_stack([np.tile(q[:1], 201), grid, np.tile(q[2:], (201, 1))]))[:, 0]
    k = int(np.flatnonzero(side[:-1] != side[1:])[0])
    a, b = grid[k], grid[k + 1]
    for _ in range(50):
        m = 0.5 * (a + b)
        if flags(chain, np.r_[q[0], m, q[2:]])[0, 0] == side[k]:
            a = m
        else:
            b = m
    return 0.5 * (a + b)


@pytest.mark.parametrize("j1", ["free", "upper", "lower"])
def test_a_target_a_hair_from_a_singularity_surface_keeps_its_configuration(j1):
    # sweep 9 (10 000 position-only targets): the nominal wrist point 0.1 mm from the shoulder plane, the
    # calibrated command near the nominal solution landed on the plane's other side, its flags differed, and the
    # command was sought elsewhere on the branch (j4 turned by 185 deg, the whole list refused). Here: targets
    # 2e-5 rad either side of the shoulder singularity, a calibration of 0.5 mm at the flange; sweep 11: also with
    # joint 1 on a limit, where the local solve goes the one-by-one way (8 of 32 refused there)
    nominal = load_model("aubo_i5")
    chain = nominal.chain
    p = parameter_values(chain)
    p[list(parameter_names(chain)).index("flange.z")] += 5e-4
    p += np.random.default_rng(0).normal(0, 1e-4, len(p))
    calibrated = replace(nominal, chain=with_parameters(chain, p))
    q = np.radians([20.0, 0.0, 60.0, 10.0, 70.0, 30.0])
    q[0] = {"free": q[0], "upper": chain.upper[0], "lower": chain.lower[0]}[j1]
    surface = _shoulder_surface(chain, q)
    crossed = 0
    for s in (-1, 1):
        qn = np.r_[q[0], surface + s * 2e-5, q[2:]]
        res = compensate(calibrated, nominal, CartesianTargets(["A"], fk(chain, qn[None]), True, qn[None]))
        assert np.degrees(np.abs(res.q - res.q_nominal).max()) < 0.5
        assert res.residual_m.max() < 1e-9
        crossed += int((flags(calibrated.chain, res.q) != flags(chain, res.q_nominal)).any())
    assert j1 != "free" or crossed  # the case at issue: the command's flags are not its nominal solution's


def test_the_largest_correction_is_said_per_kind_of_joint():
    # sweep 11: a prismatic torso's metres and the arm's radians were one "largest joint correction (joint units)"
    from calib.robots.chain import PRISMATIC, Chain, Joint
    from calib.robots.model import RobotModel
    from calib.workflows.compensate import Compensation, summary

    chain = Chain("slide", "dh", (Joint("lift", kind=PRISMATIC, lower=0.0, upper=0.5), Joint("turn", a=0.4)))
    model = RobotModel(chain, length_unit="mm", angle_unit="deg")
    q_nom = np.array([[0.1, 0.5], [0.2, 1.0]])
    q = q_nom + [[0.0003, np.radians(0.02)], [0.0001, np.radians(0.05)]]
    res = Compensation(["a", "b"], q, q_nom, np.tile(np.eye(4), (2, 1, 1)), np.zeros(2), np.zeros(2), "T",
                       np.eye(4), True, np.array([True, True]))
    line = summary(res, model, CartesianTargets(["a", "b"], np.tile(np.eye(4), (2, 1, 1)), True))[1]
    assert "largest joint correction from the nominal solution 0.05 deg and 0.3 mm (revolute, prismatic)" in line


@pytest.mark.parametrize("d, ok", [(0.01, True), (0.03, False)])
def test_a_slides_correction_is_limited_and_said_in_its_length_unit(d, ok):
    # sweep 20B: a prismatic joint's change was held to the revolute joints' 5 deg read as m (87 mm) and said
    # in degrees ("moves j3 by 5.44 deg"; it had moved 95 mm)
    from calib.robots.chain import PRISMATIC, Chain, Joint
    from calib.robots.model import RobotModel

    def slide(lift_d):
        return Chain("slide", "dh", (Joint("lift", kind=PRISMATIC, d=lift_d, lower=0.0, upper=0.5),
                                     Joint("turn", a=0.4, lower=-3.0, upper=3.0)))

    nominal = RobotModel(slide(0.0), length_unit="mm", angle_unit="deg", targets={"T": np.zeros(3)})
    calibrated = replace(nominal, chain=slide(d))
    q = np.array([[0.2, 0.5]])
    targets = CartesianTargets(["A"], fk(nominal.chain, q), True, q)
    if ok:
        res = compensate(calibrated, nominal, targets)
        assert res.q[0, 0] == pytest.approx(0.2 - d, abs=1e-9)
    else:
        with pytest.raises(ReachError, match=re.escape("moves lift by 30 mm from the nominal controller's solution, "
                                                       "more than the 20 mm a calibration corrects")):
            compensate(calibrated, nominal, targets)


def test_reference_joints_a_hair_beyond_a_limit_are_taken_with_a_limit_margin(virtual, tmp_path, capsys):
    # sweep 20B: a robot's own recorded joints (TIAGo's torso 0.350181 against 0.35) could not be references
    _, model, _, q_true, _ = virtual
    model_path = tmp_path / "model.toml"
    save_model(model, model_path)
    q = q_true[:2].copy()
    q[0, 0] = model.chain.upper[0] + np.radians(0.01)
    p = (fk(model.chain, q) @ target_transforms(model, ["T1"])[0])[:, :3, 3]
    _write_targets(tmp_path / "t.csv", ["A", "B"], p * 1e3, q=q / DEG)
    argv = ["compensate", str(model_path), str(tmp_path / "t.csv"), "--out", str(tmp_path / "j.csv")]
    assert main(argv) == 2
    assert "--limit-margin M accepts joints up to M beyond" in capsys.readouterr().err
    assert main(argv + ["--limit-margin", "0.1"]) == 0
    rows = _read_csv(tmp_path / "j.csv")
    assert float(rows[0]["q1"]) <= np.degrees(model.chain.upper[0]) + 1e-9  # the command within the limits
    assert max(float(r["residual_mm"]) for r in rows) < 1e-6


def test_a_default_nominal_with_other_joint_names_says_to_give_the_nominal():
    """sweep 15B: a model calibrated from AUBO's URDF is named aubo_i5 like the built-in, with the URDF's joint
    names: the default nominal (the built-in) does not fit it, and the error says how to give the right one."""
    model = load_model("aubo_i5")
    chain = replace(model.chain, joints=tuple(replace(j, name=f"urdf_{j.name}") for j in model.chain.joints))
    with pytest.raises(InputError, match=r"differ from the calibrated model's .*--nominal NAME\|PATH"):
        nominal_for(replace(model, chain=chain))


def test_a_predicted_positions_file_is_compensated_for_the_target_it_names(virtual, tmp_path, capsys):
    """sweep 16B: calib predict's pose,target,x,y,z,sigma rows of T2, compensated, were reached with T1 (the
    model's first target) without a word: the true robot's T2 55 mm off. The column is checked against the TCP."""
    cell, model, _, q_true, _ = virtual
    model_path = tmp_path / "model.toml"
    save_model(model, model_path)
    p = predict_positions(cell.truth, q_true[:6], ["T2"] * 6) * 1e3  # true positions of T2, measurement frame
    path = tmp_path / "t2.csv"
    path.write_text("pose,target,x,y,z,sigma\n" + "".join(f"V{k},T2,{x:.6f},{y:.6f},{z:.6f},0.01\n"
                                                         for k, (x, y, z) in enumerate(p)))
    args = ["compensate", str(model_path), str(path), "--frame", "measurement", "--out", str(tmp_path / "j.csv")]
    assert main(args) == 2
    assert "row 2: column 'target' says 'T2', the TCP reached is 'T1'" in capsys.readouterr().err
    assert not (tmp_path / "j.csv").exists()
    assert main(args + ["--tcp", "T2"]) == 0
    q = np.array([[float(r[f"q{k}"]) for k in range(1, 7)] for r in _read_csv(tmp_path / "j.csv")]) * DEG
    assert rms(true_errors_mm(cell, q, p * 1e-3, tcp="T2")) < 0.05


def test_a_command_moved_by_an_implausible_deflection_names_the_compliance():
    # sweep 24J: with k = 1e-2 rad/(N m) the refusal blamed 'a singularity near?' for a 16 deg correction, k tau
    from calib.errors import ReachError

    nominal = replace(load_model("aubo_i5"), targets={"T1": np.array([0.0, 0.0, 0.06])}, measurement_to_base=np.eye(4))
    soft = replace(nominal, compliance={"j2": 1e-2})
    q = np.radians([[10.0, 60.0, 60.0, 10.0, 80.0, 0.0]])  # 19 N m on j2: 10.8 deg of deflection
    t = base_targets(nominal, predict_positions(nominal, q, ["T1"]))
    with pytest.raises(ReachError, match=r"moves j2 by .* deg of it the model's gravity deflection k \* tau: are its "
                                         r"compliances plausible\?"):
        compensate(soft, nominal, replace(t, q_ref=q))


def test_commands_at_a_joint_limit_of_a_compliant_robot(tmp_path):
    """A command a hair inside a joint limit whose gravity deflection points out of it: its effective joints lie
    beyond the limit, which the IK solving for them must allow (the command's own limits are what the robot
    keeps); the command is found again to 1e-9 rad. Beyond the limit by more than the hair, refused. The nominal
    model, 1 mm off, reaches such a pose on the command's branch only beyond the limit: no nominal solution,
    the command still found (it raised 'only on other branches')."""
    truth = simulate_set("aubo_i5", tmp_path / "set", 10, 0, seed=4, preset="aubo_i5_paper", compliance=True).truth
    nominal = load_model("aubo_i5")
    tcp, tool = tcp_transform(truth, None)
    rng = np.random.default_rng(1)
    q, up = [], truth.chain.upper
    while len(q) < 6:  # j2 and j3 a hair inside a limit, deflected outwards by their own gravity load
        base = rng.uniform(-1.0, 1.0, 6)
        base[4] = np.copysign(max(abs(base[4]), 0.3), base[4])  # away from the wrist singularity
        for k in (1, 2):
            for side in (1.0, -1.0):
                qq = base.copy()
                qq[k] = side * (up[k] - 1e-6)
                if side * (effective_joints(truth, qq[None])[0, k] - qq[k]) > 1e-5:
                    q.append(qq)
    q = np.array(q[:6])
    poses = fk(truth.chain, effective_joints(truth, q)) @ tool
    targets = CartesianTargets([f"L{k}" for k in range(len(q))], poses, False, q_ref=q)
    res = compensate(truth, nominal, targets)
    np.testing.assert_allclose(res.q, q, atol=1e-9)
    assert np.all(res.q <= up) and np.all(res.q >= truth.chain.lower) and res.residual_m.max() < 1e-9
    assert not res.nominal_reached.all()  # the nominal model on the branch only beyond the limit
    # the same poses, each reached by a command beyond its limit by 1e-4 rad: refused, naming the joint
    for qq in q[:2]:
        k = int(np.argmax(np.abs(qq) > up - 1e-5))
        beyond = qq.copy()
        beyond[k] = np.sign(qq[k]) * (up[k] + 1e-4)
        pose = fk(truth.chain, effective_joints(truth, beyond[None])) @ tool
        with pytest.raises(ReachError, match=rf"j{k + 1} beyond its limits once the compliance deflection"):
            compensate(truth, nominal, CartesianTargets(["B"], pose, False, q_ref=qq[None]))


def test_the_summary_of_targets_no_nominal_solution_reaches(tmp_path):
    """Every target out of the nominal model's reach (only the calibrated one's): the summary says so (it raised
    on the empty list of corrections)."""
    from calib.workflows.compensate import summary

    ur5 = load_model("ur5")
    longer = replace(ur5, chain=with_parameters(ur5.chain, parameter_values(ur5.chain) * 1.01))
    q = np.array([[0.3, -1.2, 0.05, -0.4, 0.5, 0.0]])  # the arm near stretched: 1 % longer, out of nominal reach
    t = CartesianTargets(["far"], fk(longer.chain, q), False, q_ref=q)
    res = compensate(longer, ur5, t, tcp="flange")
    assert not res.nominal_reached.any()
    lines = summary(res, longer, t)
    assert "no target the nominal model reaches" in lines[1] and "1 target the nominal model does not reach" in lines[1]


def test_position_targets_a_hair_from_a_singularity_keep_their_reference_configuration():
    """Reference joints 0.01 deg from the UR5's wrist singularity: the flags flip with hundredths of a degree, and
    the nominal solution was sought on the reference's 'branch' by restarts, far away (sweep 25C: 9 of 22
    commands more than 30 deg from their references, up to 704 deg). A solution within the correction limit of
    the target's own reference joints is its configuration."""
    ur5 = load_model("ur5")
    rng = np.random.default_rng(7)
    cal = replace(ur5, chain=with_parameters(ur5.chain, parameter_values(ur5.chain)
                                             + rng.normal(0.0, 2e-4, len(parameter_values(ur5.chain)))))
    q = rng.uniform(-2.5, 2.5, (20, 6))
    q[:, 4] = np.radians(0.01) * rng.choice([-1.0, 1.0], 20)
    t = CartesianTargets([f"W{k}" for k in range(20)], fk(cal.chain, q), True, q_ref=q)
    res = compensate(cal, ur5, t, tcp="flange")
    assert np.degrees(np.abs(res.q - q)).max() < 5.0 and res.residual_m.max() < 1e-9


def test_orientations_that_look_written_in_radians_are_warned_of(tmp_path):
    """a = 3.14159 meant as pi, read as 3.14 deg under the model's deg, compensated without a word (sweep 25C)."""
    from calib.pose_lists import read_cartesian_targets

    ur5 = load_model("ur5")
    (tmp_path / "rad.csv").write_text("name,x,y,z,a,b,c\nA,400,100,300,3.14159,0,0\nB,400,150,300,3.14159,0.3,0\n")
    (tmp_path / "deg.csv").write_text("name,x,y,z,a,b,c\nA,400,100,300,180,0,0\nB,400,150,300,180,17,0\n")
    assert any("they look like radians" in w for w in read_cartesian_targets(tmp_path / "rad.csv", ur5).warnings)
    assert read_cartesian_targets(tmp_path / "deg.csv", ur5).warnings == ()


def test_commands_that_hold_a_joint_at_its_limit_are_counted():
    """A position target reached with a joint on its end stop (the IK clips to the limits): said per joint."""
    from calib.workflows.compensate import summary

    ur5 = load_model("ur5")
    q = np.array([[0.3, -1.0, 1.2, -0.4, 0.8, 0.0], [0.2, -1.1, 1.0, -0.5, 0.9, 0.1]])
    q[0, 1] = ur5.chain.lower[1]
    t = CartesianTargets(["L", "F"], fk(ur5.chain, q), True, q_ref=q)
    res = compensate(ur5, ur5, t, tcp="flange")
    name = ur5.chain.joints[1].name
    assert summary(res, ur5, t)[0].endswith(f"(position only); 1 command with {name} at its limit")
