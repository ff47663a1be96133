"""Measurement sets made from the real datasets in ../shared/datasets (never copied into the repository), through
`calib import` from the published files as they are; the SOURCE.md of each dataset gives the column meanings."""

from __future__ import annotations

from pathlib import Path

import pytest

from calib.cli import main

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"


def dataset(name: str) -> Path:
    """Folder of a shared dataset, or skip the test with the reason."""
    path = DATASETS / name
    if not path.is_dir():
        pytest.skip(f"shared dataset {path} is not present")
    return path


def _import(args: list[str]) -> None:
    assert main(["import", *args]) == 0, f"calib import {' '.join(args)} failed"


def irb120_set(out: Path) -> Path:
    """ABB IRB 120 (Wu et al. 2015): 36 configurations x 3 points to calibrate, test set 1 (its own point P4)
    to validate. mm, deg; the instrument's uncertainty is not published: 0.05 mm is assumed."""
    src = dataset("abb_irb120_wu2015")
    _import(["points-csv", str(src / "irb120_calibration_36poses_3points.csv"), "--model", "abb_irb120",
             "--validation", str(src / "irb120_test1_10poses.csv"), "--validation-target", "P4",
             "--sigma", "0.05", "--kind", "3-D point measurements (Wu et al. 2015)", "--out", str(out)])
    return out


def ur5_set(out: Path, six_dof: bool = True, every: int | None = 3) -> Path:
    """UR5 + Leica AT960 (TU Wien): every repeated tracker sample of the 27 poses as a row (positions, mm;
    joints, rad; probe orientation as a quaternion when ``six_dof``).

    The probe's RotX/RotY/RotZ are radians (SOURCE.md says degrees; their range is +-2.8 and only radians make
    the relative rotations between poses agree with the controller's, to 0.06 deg), ``R = Rz Ry Rx``, and
    given in a frame turned +90 deg about the tracker's z axis from the frame of X/Y/Z: fitting the orientation
    frame alone lands 90.0 deg from the position registration, and with ``Rz(90 deg)`` applied the nominal
    model fits the orientations to 0.15 deg RMS. Every ``every``-th pose (3, 6, ...) is held out as
    validation.csv (the dataset has no validation set of its own); ``every=None`` keeps all poses."""
    src = dataset("ur5_leica_tuwien")
    args = ["leica-tscan", str(src / "ltTscanVALUes.txt"), "--joints", str(src / "191117_joints.txt"),
            "--model", "ur5", "--sigma", "0.015", "--kind", "Leica AT960 laser tracker, 6-DoF probe",
            "--out", str(out)]
    if six_dof:
        args += ["--probe-angles", "rad", "--probe-turn-deg", "90"]
    if every:
        args += ["--hold-out-every", str(every)]
    _import(args)
    return out


TIAGO_JOINTS = ["torso_lift_joint"] + [f"arm_{k}_joint" for k in range(1, 8)]


def tiago_set(out: Path, points=(1, 2, 3, 4)) -> Path:
    """TIAGo + Qualisys (FIGAROH): the virtual points ``points`` (of 1..4) of the hand's rigid body as targets
    M1..M4; the 2021-11-30 file calibrates, the 2021-11-26 file (another day) validates. m, rad. The torso
    reads up to 0.2 mm past its URDF limit, hence limit_margin."""
    src = dataset("tiago_qualisys_figaroh")
    _import(["qualisys-static", str(src / "qualisys_2021-11-30_static_postures.csv"),
             "--validation", str(src / "qualisys_2021-11-26_static_postures.csv"),
             "--model", str(src / "tiago_48_schunk.urdf"), "--base-link", "base_link",
             "--tip-link", "wrist_ft_tool_link", "--urdf-joints", ",".join(TIAGO_JOINTS),
             "--markers", ",".join(map(str, points)), "--limit-margin", "0.001", "--out", str(out)])
    return out
