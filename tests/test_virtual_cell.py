"""The virtual cell: reproducible byte for byte, loadable, consistent with its truth and its declared noise."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from calib.workflows.identify import calibrate
from calib.errors import InputError
from calib.measurements import load_set
from calib.robots.model_file import load_model
from calib.robots.predict import predict_positions
from calib.virtual_cell import PRESETS, Tracker, make_cell, measure, random_poses, simulate_set

N_POSES, N_VAL = 30, 10


def files_of(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    """A default-preset set and the virtual cell behind it."""
    out = tmp_path_factory.mktemp("sim") / "set"
    cell = simulate_set("aubo_i5", out, N_POSES, N_VAL, seed=7)
    return out, cell


def test_same_seed_same_bytes_other_seed_differs(tmp_path, sim):
    out, _ = sim
    again = tmp_path / "again"
    simulate_set("aubo_i5", again, N_POSES, N_VAL, seed=7)
    a, b = files_of(out), files_of(again)
    assert sorted(a) == [".calib", "README.md", "cell.toml", "poses.csv", "truth.toml", "validation.csv"]
    assert a.keys() == b.keys()
    for name in a:
        assert a[name] == b[name], name
    other = tmp_path / "other"
    simulate_set("aubo_i5", other, N_POSES, N_VAL, seed=8)
    c = files_of(other)
    for name in ("poses.csv", "validation.csv", "truth.toml"):
        assert c[name] != a[name], name


def test_written_set_loads(sim):
    out, _ = sim
    s = load_set(out)
    assert (s.length_unit, s.angle_unit) == ("mm", "deg")
    assert len(s.calibration) == 3 * N_POSES and len(set(s.calibration.pose)) == N_POSES
    assert len(s.validation) == 3 * N_VAL and len(set(s.validation.pose)) == N_VAL
    assert list(s.model.targets) == ["T1", "T2", "T3"]
    assert s.instrument.sigma == pytest.approx(Tracker().a) and s.instrument.sigma_per_m == pytest.approx(Tracker().b)
    assert s.warnings == []


def test_truth_file_is_the_virtual_cell(sim):
    out, cell = sim
    truth = load_model(out / "truth.toml")
    s = load_set(out)
    q, t = s.calibration.q, s.calibration.target
    np.testing.assert_allclose(predict_positions(truth, q, t), predict_positions(cell.truth, q, t), rtol=0, atol=1e-9)


def _joint_jacobian_sq(model, q, targets, h=1e-7) -> np.ndarray:
    """(m,) sum over joints and coordinates of (d position / d q_k)^2, m^2/rad^2 (finite differences)."""
    p0 = predict_positions(model, q, targets)
    total = np.zeros(len(q))
    for k in range(q.shape[1]):
        dq = np.zeros(q.shape[1])
        dq[k] = h
        total += np.sum(((predict_positions(model, q + dq, targets) - p0) / h) ** 2, axis=1)
    return total


def test_truth_reproduces_measurements_within_declared_noise(sim):
    """Residual of the truth = tracker noise (the declared sigma) + the default preset's joint jitter."""
    out, _ = sim
    truth = load_model(out / "truth.toml")
    s = load_set(out)
    for m in (s.calibration, s.validation):
        res = m.xyz - predict_positions(truth, m.q, m.target)
        rep = PRESETS["default"].repeatability
        var = m.sigma ** 2 + rep ** 2 * _joint_jacobian_sq(truth, m.q, m.target) / 3  # per coordinate
        ratio = np.sqrt(np.mean(res ** 2)) / np.sqrt(np.mean(var))
        assert 0.5 < ratio < 2.0, ratio
        assert np.abs(res).max() < 10 * np.sqrt(var.max())


def test_tracker_noise_matches_declared_sigma():
    """Without joint jitter the normalised residuals have unit RMS; without noise the truth is exact."""
    rng = np.random.default_rng(3)
    model = load_model("aubo_i5")
    preset = replace(PRESETS["default"], repeatability=0.0)
    cell = make_cell(model, rng, preset)
    q = random_poses(cell, 200, rng)
    _, names, xyz = measure(cell, q, rng)
    q_rows = np.repeat(q, len(cell.truth.targets), axis=0)
    exact = predict_positions(cell.truth, q_rows, names)
    sigma = cell.tracker.a + cell.tracker.b * np.linalg.norm(exact, axis=1)
    z = (xyz - exact) / sigma[:, None]
    assert 0.93 < np.sqrt(np.mean(z ** 2)) < 1.07
    assert abs(z.mean()) < 0.1

    silent = replace(cell, tracker=replace(cell.tracker, a=0.0, b=0.0))
    _, names, xyz = measure(silent, q[:10], rng)
    np.testing.assert_allclose(xyz, predict_positions(cell.truth, q_rows[:30], names), rtol=0, atol=1e-12)


def test_poses_within_limits_and_far_from_tracker(sim):
    out, cell = sim
    s = load_set(out)
    truth = load_model(out / "truth.toml")
    lo, hi = s.model.chain.lower, s.model.chain.upper
    for m in (s.calibration, s.validation):
        assert np.all(m.q >= lo) and np.all(m.q <= hi)
        true_xyz = predict_positions(truth, m.q, m.target)  # tracker at the origin of the measurement frame
        assert np.linalg.norm(true_xyz, axis=1).min() >= Tracker().min_distance
        base_xyz = predict_positions(replace(truth, measurement_to_base=None), m.q, m.target)
        assert base_xyz[:, 2].min() > 0.05  # above the floor of the cell
    # the tracker is 2.5-4 m from the base
    assert 2.5 <= np.linalg.norm(cell.truth.measurement_to_base[:3, 3]) <= 4.2


def test_paper_preset_geometric_error_after_registration(tmp_path):
    # seed 0 is the bundled data/aubo_i5 cell (same true robot, fewer poses). The preset's ~1 mm position error
    # is the ISO test's pose accuracy (tests/test_iso_simulate.py); what a registration (frame and targets) leaves
    # over the whole workspace is the geometric part, about 0.3 mm, which calibration removes
    simulate_set("aubo_i5", tmp_path / "paper", 30, 0, seed=0, preset="aubo_i5_paper")
    r = calibrate(load_set(tmp_path / "paper"), level="registration")
    assert 0.2 <= r.calibration.after.rms_mm <= 0.5


def test_existing_output_folder_needs_force(tmp_path):
    out = tmp_path / "set"
    out.mkdir()
    (out / "keep.txt").write_text("mine\n")
    with pytest.raises(InputError) as info:
        simulate_set("aubo_i5", out, 5, 0, seed=1)
    assert str(out) in str(info.value) and "force" in str(info.value)
    assert files_of(out) == {"keep.txt": b"mine\n"}
    with pytest.raises(InputError, match="not written by calib"):  # --force never replaces the user's own folder
        simulate_set("aubo_i5", out, 5, 0, seed=1, force=True)
    assert files_of(out) == {"keep.txt": b"mine\n"}
    own = tmp_path / "own"
    simulate_set("aubo_i5", own, 5, 0, seed=1)
    simulate_set("aubo_i5", own, 5, 0, seed=2, force=True)  # a folder calib wrote: replaced
    assert sorted(files_of(own)) == [".calib", "README.md", "cell.toml", "poses.csv", "truth.toml"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["own", "set"]  # no .partial / .old / .lock left over


def test_output_written_all_or_nothing(tmp_path, monkeypatch):
    """A failure while writing leaves no folder (new) or the old folder intact (force), and no debris."""
    real = Path.write_text

    def failing(self, *args, **kwargs):
        if self.name == "truth.toml":
            raise OSError("disk full")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", failing)
    out = tmp_path / "set"
    with pytest.raises(InputError, match="cannot write: disk full"):
        simulate_set("aubo_i5", out, 5, 2, seed=1)
    assert list(tmp_path.iterdir()) == []

    monkeypatch.setattr(Path, "write_text", real)
    simulate_set("aubo_i5", out, 5, 2, seed=1)
    old = files_of(out)
    monkeypatch.setattr(Path, "write_text", failing)
    with pytest.raises(InputError, match="cannot write: disk full"):
        simulate_set("aubo_i5", out, 6, 2, seed=2, force=True)
    assert files_of(out) == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set"]


def test_a_set_simulated_from_a_model_file_names_it_from_the_set_folder(tmp_path, monkeypatch):
    # `calib simulate arm.toml --out cell` run beside arm.toml: cell.toml's paths are read from the set's folder,
    # so the model is named relative to it (it was written as given, and the set could not be read)
    from calib.robots.model_file import model_to_toml

    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "arm.toml").write_text(model_to_toml(load_model("ur5")))
    monkeypatch.chdir(tmp_path)
    simulate_set("models/arm.toml", Path("sets") / "cell", 8, 0, seed=1)
    assert 'model = "../../models/arm.toml"' in (tmp_path / "sets" / "cell" / "cell.toml").read_text()
    monkeypatch.chdir(tmp_path / "models")  # from anywhere
    s = load_set(tmp_path / "sets" / "cell")
    assert s.model.chain.dof == 6 and len(s.calibration) == 8 * len(s.model.targets)
    simulate_set("ur5", tmp_path / "builtin", 4, 0, seed=1)
    assert 'model = "ur5"' in (tmp_path / "builtin" / "cell.toml").read_text()


def test_compliance_without_a_mass_model_names_the_option_and_model(tmp_path):
    # it named only the robot ("ur5: joint compliance needs ...", sweep 4), and nothing was written
    with pytest.raises(InputError, match="--compliance: model ur5 has no mass model"):
        simulate_set("ur5", tmp_path / "s", 10, 0, 0, compliance=True)
    assert not (tmp_path / "s").exists()


def test_the_bundled_set_is_what_the_readme_command_makes(tmp_path):
    """data/aubo_i5 (its calibration set and ISO recordings) is the README's first command's output byte for byte
    (sweep 25A: its truth.toml kept the centres of mass from before their correction to MDH frames); the
    compensated re-run needs a calibration first and is left out."""
    from calib.cli import main

    bundled = Path(__file__).resolve().parents[1] / "data" / "aubo_i5"
    out = tmp_path / "aubo_i5"
    assert main(["simulate", "aubo_i5", "--out", str(out), "--poses", "100", "--validation", "50", "--seed", "0",
                 "--preset", "aubo_i5_paper", "--iso", "--force"]) == 0
    made = {k: v for k, v in files_of(out).items() if k != "README.md"}  # README.md names the output folder
    kept = {k: v for k, v in files_of(bundled).items()
            if k in made or not k.startswith(("iso_compensated", "calibration", "README.md"))}
    assert made.keys() == kept.keys()
    assert [k for k in made if made[k] != kept[k]] == []
