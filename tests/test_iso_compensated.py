"""The ISO 9283 test re-run with compensated commands on the virtual AUBO-i5: the measured 'after'."""

import json

import pytest

from calib.cli import main


@pytest.fixture(scope="module")
def rerun(tmp_path_factory):
    base = tmp_path_factory.mktemp("comp")
    s, cal = base / "set", base / "cal"
    args = ["aubo_i5", "--poses", "40", "--validation", "0", "--seed", "5", "--preset", "aubo_i5_paper", "--iso"]
    assert main(["simulate", *args, "--out", str(s)]) == 0
    assert main(["identify", str(s), "--out", str(cal), "--quiet"]) == 0
    # the same seed: the same true robot, now driven with the calibrated model's commands
    assert main(["simulate", *args, "--out", str(s), "--force", "--iso-controller", str(cal / "model.toml")]) == 0
    assert main(["identify", str(s), "--out", str(cal), "--quiet", "--force"]) == 0
    return s, cal


def test_compensated_rerun_brings_pose_accuracy_below_0_1_mm(rerun):
    _, cal = rerun
    iso = json.loads((cal / "iso.json").read_text())
    before, after = iso["pose"]["Avg"]["AP_p"], iso["compensated"]["pose"]["Avg"]["AP_p"]
    assert 0.3 < before < 2.0  # the nominal controller: about a millimetre, as in the paper
    assert after < 0.1
    # repeatability is the robot's, not the model's: unchanged within its sampling spread
    assert iso["compensated"]["pose"]["Avg"]["RP_l"] == pytest.approx(iso["pose"]["Avg"]["RP_l"], rel=0.3)
    # path accuracy improves too, down to the servo-dynamics part
    assert iso["compensated"]["path"]["Avg"]["AT_p"] < 0.5 * iso["path"]["Avg"]["AT_p"]


def test_report_shows_the_measured_and_the_predicted_after_side_by_side(rerun):
    _, cal = rerun
    md = (cal / "report.md").read_text()
    assert "After (measured): a re-run of the test with compensated commands." in md
    assert "After (predicted): from the calibrated model" in md
    assert "| AP_p mm before | AP_p mm after (predicted) | AP_p mm after (measured) |" in md
    iso = json.loads((cal / "iso.json").read_text())
    assert (f"| Avg | {iso['pose']['Avg']['AP_p']:.4f} | {iso['after']['pose']['Avg']['AP_p']:.4f} | "
            f"{iso['compensated']['pose']['Avg']['AP_p']:.4f} |") in md
