"""Virtual ISO 9283 recordings: determinism, independence from the set's draws, the paper's ranges."""

import numpy as np
import pytest

from calib.fileio import write_folder
from calib.iso.recordings import load_iso
from calib.iso.virtual import IsoSettings, simulate_iso
from calib.iso.tables import evaluate
from calib.robots.model_file import load_model
from calib.virtual_cell import PRESETS, _cell_toml, make_cell, simulate_set

SEED = 0  # the bundled data/aubo_i5 cell


def paper_cell(seed):
    return make_cell(load_model("aubo_i5"), np.random.default_rng(seed), PRESETS["aubo_i5_paper"])


def write_iso_set(path, seed, settings):
    cell = paper_cell(seed)
    files = simulate_iso(cell, seed, settings)
    files["cell.toml"] = _cell_toml("aubo_i5", cell, 1e-3) + files["cell.toml"]
    write_folder(path, files)
    return path


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    """ISO results of the bundled cell's true robot, 10 cycles."""
    path = write_iso_set(tmp_path_factory.mktemp("iso") / "set", SEED, IsoSettings(cycles=10))
    return evaluate(load_iso(path))


def test_same_seed_same_text_other_seed_other_text():
    small = IsoSettings(cycles=3, traces=3, stab_trials=2)
    a = simulate_iso(paper_cell(5), 5, small)
    b = simulate_iso(paper_cell(5), 5, small)
    assert a == b
    assert sorted(a) == ["README.md", "cell.toml", "iso/commanded.csv", "iso/path.csv", "iso/path_commanded.csv",
                         "iso/pose.csv", "iso/registration.csv", "iso/stabilization.csv"]
    c = simulate_iso(paper_cell(6), 6, small)
    assert c["iso/pose.csv"] != a["iso/pose.csv"] and c["iso/path.csv"] != a["iso/path.csv"]
    assert c["iso/commanded.csv"] == a["iso/commanded.csv"]  # the cube does not depend on the seed
    header = a["iso/pose.csv"].splitlines()[0]
    assert header == "cycle,pose,x,y,z,a,b,c,q1,q2,q3,q4,q5,q6"
    assert len(a["iso/pose.csv"].splitlines()) == 1 + 3 * 5
    assert len(a["iso/registration.csv"].splitlines()) == 1 + 4
    assert 'frame = "measurement"' in a["cell.toml"] and 'tcp = "T1"' in a["cell.toml"]


def test_iso_leaves_the_sets_own_files_unchanged(tmp_path):
    plain = tmp_path / "plain"
    iso = tmp_path / "iso"
    simulate_set("aubo_i5", plain, 8, 4, seed=11, preset="aubo_i5_paper")
    simulate_set("aubo_i5", iso, 8, 4, seed=11, preset="aubo_i5_paper", iso=True)
    for name in ("poses.csv", "validation.csv", "truth.toml"):
        assert (plain / name).read_bytes() == (iso / name).read_bytes()
    cell = (iso / "cell.toml").read_text()
    assert cell.startswith((plain / "cell.toml").read_text()) and "\n[iso]\n" in cell
    assert (iso / "README.md").read_text().startswith((plain / "README.md").read_text())
    assert sorted(p.name for p in (iso / "iso").iterdir()) == [
        "commanded.csv", "path.csv", "path_commanded.csv", "pose.csv", "registration.csv", "stabilization.csv"]
    again = tmp_path / "again"
    simulate_set("aubo_i5", again, 8, 4, seed=11, preset="aubo_i5_paper", iso=True)
    for p in (iso / "iso").iterdir():
        assert p.read_bytes() == (again / "iso" / p.name).read_bytes()


def test_pose_repeatability_in_the_papers_range(paper):
    # paper: RP_l 0.026-0.055 mm per pose, 0.037 on average
    assert 0.02 <= paper["pose"]["Avg"]["RP_l"] <= 0.06
    assert all(0.015 <= r["RP_l"] <= 0.08 for r in paper["pose"].values())


def test_pose_accuracy_in_the_papers_range(paper):
    # paper: AP_p 0.21-1.93 mm per pose, 1.02 on average (a robot that was never calibrated)
    assert 0.5 <= paper["pose"]["Avg"]["AP_p"] <= 1.5


def test_distance_repeatability_in_the_papers_range(paper):
    assert 0.02 <= paper["distance"]["Avg"]["RD_l"] <= 0.06
    assert list(paper["distance"]) == ["P1-P2", "P1-P3", "P2-P4", "P2-P5", "P3-P5", "Avg"]


def test_pose_accuracy_about_1mm_typical_seed(tmp_path):
    # the preset's "position errors about 1 mm, as measured in the paper": the median over seeds is in its range
    ap = []
    for seed in range(8):
        folder = write_iso_set(tmp_path / f"s{seed}", seed, IsoSettings(cycles=3, traces=2, stab_trials=1))
        ap.append(evaluate(load_iso(folder))["pose"]["Avg"]["AP_p"])
    assert 0.5 <= np.median(ap) <= 1.5, ap


def test_distance_accuracy_in_the_papers_range(paper):
    # paper: |AD_p| 0.073-0.096 mm per pair. The preset's error is mostly rigid over the cube (a TCP offset
    # the registration cannot absorb); its geometric errors still bend the cube a little
    ad = [abs(r["AD_p"]) for k, r in paper["distance"].items() if k != "Avg"]
    assert np.mean(ad) < 0.15 and max(ad) < 0.25, ad


def test_path_accuracy_and_repeatability_in_the_papers_range(paper):
    # paper: AT_p 0.76-0.94 mm, RT_p 0.075-0.086 mm
    avg = paper["path"]["Avg"]
    assert 0.5 <= avg["AT_p"] <= 1.2
    assert 0.05 <= avg["RT_p"] <= 0.12
    assert avg["m"] == 50 and avg["n"] == 10
    assert abs(avg["AV"]) < 1.0  # steady speed close to the commanded 250 mm/s


def test_stabilization_in_the_papers_range(paper):
    # paper: 0.052-0.058 s and 0.124-0.135 mm in the 0.1 mm band; 0 in the 0.5 and 1 mm bands
    stab = paper["stabilization"]
    assert list(stab) == ["P1", "P3"]
    for bands in stab.values():
        assert 0.02 <= bands["0.1"]["t_s"] <= 0.1
        assert 0.05 <= bands["0.1"]["OV"] <= 0.2
        for band in ("0.5", "1.0"):
            assert bands[band] == {"t_s": 0.0, "t_max_s": 0.0, "OV": 0.0}


def test_a_robot_the_virtual_cube_does_not_suit_is_told_so(tmp_path):
    # sweep 17B: a SCARA's refusal named P1's position only, as if the user had chosen it
    from calib.errors import InputError
    from models import SCARA

    model = tmp_path / "scara.toml"
    model.write_text(SCARA)
    with pytest.raises(InputError, match="the virtual ISO 9283 test's cube .* does not suit scara: P1"):
        simulate_set(str(model), tmp_path / "s", 20, 0, seed=1, iso=True)
    assert not (tmp_path / "s").exists()
