"""The robot's joint jitter as a third component of the pose noise (identification.joint_noise): its moment
equations against dense traces, its columns on DH, MDH and URDF chains, its solution's rules, and the
virtual cells where a pose's targets share the robot's joint error."""

from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
from models import SCARA
from test_repeats import JITTER, _fit

import identification.solver as solver
from calib.robots.chain import parameter_names
from calib.robots.model_file import load_model
from calib.robots.urdf import load_urdf_chain
from identification.joint_noise import JitterSums, jitter_columns, jitter_sums, solve

TIAGO_URDF = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "tiago_qualisys_figaroh" / \
    "tiago_48_schunk.urdf"


@pytest.mark.parametrize("samples, targets", [(2, None), (1, ["T1", "T3"])])
def test_moment_equations_match_dense_traces(samples, targets, monkeypatch):
    # E[r^T B r] = tr(B M V M) for the forms B (scatter about the pose means, RSS, joint form) and the
    # components V (own, shared shift, joints), every matrix written out (rows excluded too)
    captured = {}
    monkeypatch.setattr(solver, "joint_solve", lambda M, y: captured.update(M=M.copy(), y=y.copy()))
    _, pb, _, _, fit, _ = _fit("aubo_i5", samples, seed=1, targets=targets)
    w = np.ones(pb.m)
    w[::7] = 0.0
    solver.covariance(pb, fit.state, fit.estimated, w)
    active = np.repeat(w > 0, pb.n_res)  # the excluded rows' coordinates out
    r, J = pb.residuals_and_jacobian(fit.state, w)
    r, J = r[active], J[active]
    Je, Jq = J[:, fit.estimated], J[:, jitter_columns(pb.chain)]
    n = len(r)
    config, coord = np.repeat(pb.configuration, pb.n_res)[active], np.tile(np.arange(pb.n_res), pb.m)[active]
    same = config[:, None] == config[None, :]
    Vu = (same & (coord[:, None] == coord[None, :])).astype(float)
    Vq = (Jq @ Jq.T) * same
    B_W = np.eye(n) - Vu / Vu.sum(axis=1)[:, None]  # each row less its pose's mean (a single row: 0)
    M = np.eye(n) - Je @ np.linalg.solve(Je.T @ Je, Je.T)
    dense = np.array([[np.sum(B * (M @ V @ M)) for V in (np.eye(n), Vu, Vq)] for B in (B_W, np.eye(n), Vq)])
    np.testing.assert_allclose(captured["M"], dense, rtol=1e-9)
    np.testing.assert_allclose(captured["y"], [r @ B_W @ r, r @ r, r @ Vq @ r], rtol=1e-9)


def test_jitter_columns_are_the_revolute_joints_zeros(tmp_path):
    aubo = load_model("aubo_i5").chain
    assert [parameter_names(aubo)[i] for i in jitter_columns(aubo)] == [f"j{i}.theta" for i in range(1, 7)]
    path = tmp_path / "scara.toml"
    path.write_text(SCARA)
    scara = load_model(str(path)).chain  # R R P R: the slide's zero is a length, left out
    assert [parameter_names(scara)[i] for i in jitter_columns(scara)] == ["j1.theta", "j2.theta", "j4.theta"]
    if not TIAGO_URDF.is_file():
        pytest.skip(f"TIAGo URDF not found at {TIAGO_URDF} (shared datasets folder missing)")
    joints = ["torso_lift_joint"] + [f"arm_{i}_joint" for i in range(1, 8)]
    tiago = load_urdf_chain(TIAGO_URDF, "base_link", "wrist_ft_tool_link", joints)
    assert [parameter_names(tiago)[i] for i in jitter_columns(tiago)] == [f"{j}.offset" for j in joints[1:]]


def test_solution_rules():
    M = np.array([[10.0, 0.5, 2.0], [12.0, 8.0, 5.0], [5.0, 2.0, 9.0]])
    theta = np.array([1.0, 0.5, 0.2])
    np.testing.assert_allclose(solve(M, M @ theta), theta)
    assert solve(M, M @ np.array([1.0, 0.5, -0.2])) is None  # no joint component: the two-component split
    assert solve(np.zeros((3, 3)), np.ones(3)) is None
    # the shift negative: s^2 and tau^2 from the scatter and the RSS
    y = M @ np.array([1.0, -0.05, 0.2])
    s2, t2, tau2 = solve(M, y)
    assert t2 == 0.0
    np.testing.assert_allclose(M[:2][:, [0, 2]] @ [s2, tau2], y[:2])
    # the rows' own negative: t^2 and tau^2 from the RSS and the joint form
    y = M @ np.array([-0.05, 0.5, 0.2])
    s2, t2, tau2 = solve(M, y)
    assert s2 == 0.0
    np.testing.assert_allclose(M[1:][:, [1, 2]] @ [t2, tau2], y[1:])
    # both negative: tau^2 alone matches the RSS
    y = M @ np.array([-0.05, -0.1, 0.6])
    assert solve(M, y) == pytest.approx((0.0, 0.0, y[1] / M[1, 2]))


@pytest.mark.parametrize("model_name", ["aubo_i5", "ur5"])
def test_the_joint_jitter_is_found(model_name):
    # three targets read five times at each of 40 poses, the robot's joints jittering by JITTER between poses
    fit = _fit(model_name, 5)[-2]
    assert 0.5 * JITTER < fit.pose_noise.joints < 1.5 * JITTER
    assert 0.85 < fit.pose_noise.within < 1.15  # the tracker's noise, as declared


def test_one_target_keeps_the_two_component_split():
    # one target read five times: its joint error is one more shift of the pose, not told from it
    _, pb, _, _, fit, _ = _fit("aubo_i5", 5, targets=["T2"])
    noise = fit.pose_noise
    assert noise.joints == 0.0 and noise.shared > 2.0
    ev = pb.evaluate(fit.state, fit.weights)
    A = ev.normal_equations(fit.estimated)[0]
    Q = ev.pose_information(fit.estimated, np.ones(pb.n_poses))
    Ai = np.linalg.inv(A)
    expected = noise.within ** 2 * Ai + noise.shared ** 2 * Ai @ Q @ Ai
    np.testing.assert_allclose(fit.cov, expected, rtol=1e-8, atol=1e-12 * abs(expected).max())


def test_the_jitter_in_result_json_and_the_report(tmp_path):
    # three targets read five times at 40 poses of a virtual UR5 (joint jitter 1e-5 rad): found, written,
    # reported; a result.json written before the field still makes its report
    import json

    from calib.cli import main

    sim, out = tmp_path / "sim", tmp_path / "out"
    assert main(["simulate", "ur5", "--out", str(sim), "--poses", "40", "--validation", "10", "--samples", "5",
                 "--seed", "3"]) == 0
    assert main(["identify", str(sim), "--out", str(out), "--quiet"]) == 0
    result = json.loads((out / "result.json").read_text())
    noise = result["statistics"]["pose_noise"]
    assert 2e-6 < noise["joints_rad"] < 3e-5 and noise["joints_deg"] == pytest.approx(np.degrees(noise["joints_rad"]))
    report = (out / "report.md").read_text()
    assert f"joints land {noise['joints_deg']:.2g} deg off from pose to pose" in report
    assert f"mm per coordinate, and the joints' jitter, {noise['joints_deg']:.2g} deg per joint: " in report
    for key in ("joints_rad", "joints_deg"):
        del result["statistics"]["pose_noise"][key]
    (out / "result.json").write_text(json.dumps(result))
    assert main(["report", str(out)]) == 0
    report = (out / "report.md").read_text()
    assert "joints land" not in report and "the uncertainties allow for both" in report


@pytest.mark.parametrize("drop_target", [False, True])
def test_sums_per_cell_match_the_rows(drop_target, monkeypatch):
    # the position rows' sums from the sums per (pose, target) against the Jacobian rows themselves, those in
    # chunks of a few poses, some rows excluded, and without one target's columns (columns not in order)
    monkeypatch.setattr(solver, "CHUNK_POSES", 7)
    _, pb, _, _, fit, _ = _fit("aubo_i5", 2, targets=None)
    w = np.ones(pb.m)
    w[::5] = 0.0
    ev = pb.evaluate(fit.state, w)
    est = fit.estimated
    if drop_target:
        est = est[(est < pb.ps.target(1).start) | (est >= pb.ps.target(1).stop)]
    joints = jitter_columns(pb.chain)
    A_inv = np.linalg.inv(ev.normal_equations(est)[0])
    rows, starts = pb.pose_groups(w, single=True)
    by_rows = jitter_sums(ev.jacobian_rows, ev.r.reshape(pb.m, 3), rows, starts, est, joints, 3, A_inv)
    by_cells = solver._jitter_sums_of_cells(pb, ev, est, joints, A_inv)
    for f in fields(JitterSums):
        a, b = getattr(by_rows, f.name), getattr(by_cells, f.name)
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-9 * np.max(np.abs(a)))


def test_a_declared_sigma_far_too_small_is_named_when_the_readings_of_a_pose_scatter(tmp_path):
    # sweep 31B: a sigma declared 50 times too small failed the fit with "none of the usual mistakes explains
    # the data ... is this the robot's data and model?", the rows of a pose scattering 47 times it about their
    # common error (the instrument's own noise: no model moves it)
    from calib.cli import main
    from calib.measurements import load_set
    from calib.workflows.identify import calibrate

    sim = tmp_path / "sim"
    assert main(["simulate", "ur5", "--out", str(sim), "--poses", "40", "--validation", "10", "--seed", "0"]) == 0
    cell = (sim / "cell.toml").read_text()
    lines = [line for line in cell.splitlines() if not line.startswith("sigma_per_m")]
    (sim / "cell.toml").write_text("\n".join("sigma = 0.0002" if x.startswith("sigma =") else x for x in lines))
    r = calibrate(load_set(sim), level="geometric", select="none")
    assert r.status == "failed"
    assert "is the declared sigma (0.0002 mm) too small? About 0.009" in r.reasons[0], r.reasons
    assert "or a declared sigma far too small" in r.reasons[1]
