"""Gravity torques of the compliance level: from a URDF's inertials (every joint carries its whole subtree) and
from a model file's masses, against torques worked by hand."""

import numpy as np
import pytest

from calib.robots.compliance import gravity_torques, has_mass_model
from calib.robots.model import RobotModel
from calib.robots.model_file import chain_from_urdf_spec, load_model

G = 9.81
L1, L2, M1, M2, M3, H3 = 0.4, 0.3, 3.0, 2.0, 1.5, 0.1

# Two joints about y along x (an arm in the x-z plane); on link1, a side joint (not calibrated) carrying a
# 1.5 kg "head" 0.1 m above link1's middle.
URDF = f"""<robot name="planar">
  <link name="base"/>
  <link name="link1"><inertial><origin xyz="{L1 / 2} 0 0"/><mass value="{M1}"/>
    <inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="link2"><inertial><origin xyz="{L2 / 2} 0 0"/><mass value="{M2}"/>
    <inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="tool"/>
  <link name="head"><inertial><origin xyz="0 0 0"/><mass value="{M3}"/>
    <inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="link1"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="link1"/><child link="link2"/><origin xyz="{L1} 0 0"/>
    <axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="tip" type="fixed"><parent link="link2"/><child link="tool"/><origin xyz="{L2} 0 0"/></joint>
  <joint name="neck" type="revolute"><parent link="link1"/><child link="head"/><origin xyz="{L1 / 2} 0 {H3}"/>
    <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
</robot>
"""


def _by_hand(q):
    """Torque gravity (-z) exerts about +y of each joint: sum of m g x over the carried masses, x the mass's
    horizontal distance from the axis (a rotation by t about y takes (x, 0, z) to (x cos t + z sin t, 0, ...))."""
    t1, t2 = q
    x2 = L1 * np.cos(t1)  # joint 2
    tau2 = M2 * G * L2 / 2 * np.cos(t1 + t2)
    tau1 = G * (M1 * L1 / 2 * np.cos(t1) + M2 * (x2 + L2 / 2 * np.cos(t1 + t2))
                + M3 * (L1 / 2 * np.cos(t1) + H3 * np.sin(t1)))
    return np.array([tau1, tau2])


def test_urdf_inertials_carry_the_whole_subtree(tmp_path):
    path = tmp_path / "planar.urdf"
    path.write_text(URDF)
    chain, info = chain_from_urdf_spec({"path": str(path), "base_link": "base", "tip_link": "tool",
                                        "joints": ["j1", "j2"]}, tmp_path, "test")
    model = RobotModel(chain=chain, urdf=info)
    assert has_mass_model(model)
    q = np.array([[0.0, 0.0], [0.3, -0.7], [-1.1, 2.0]])
    np.testing.assert_allclose(gravity_torques(model, q), [_by_hand(x) for x in q], rtol=1e-9, atol=1e-9)


def test_a_calibrated_urdf_model_keeps_the_urdfs_inertials(tmp_path):
    # model.toml of a compliance fit of a URDF chain: its joints are listed, its gravity torques still the URDF's
    # (gravity_urdf), so that predict and compensate can use it (sweep 4: "needs a mass model", exit 2)
    from dataclasses import replace

    from calib.robots.model_file import model_to_toml

    path = tmp_path / "planar.urdf"
    path.write_text(URDF)
    chain, info = chain_from_urdf_spec({"path": str(path), "base_link": "base", "tip_link": "tool",
                                        "joints": ["j1", "j2"]}, tmp_path, "test")
    calibrated = replace(RobotModel(chain=chain, urdf=info), compliance={"j1": 1e-4, "j2": 2e-4})
    written = tmp_path / "out" / "model.toml"
    written.parent.mkdir()
    written.write_text(model_to_toml(calibrated))
    back = load_model(str(written))
    assert back.compliance == calibrated.compliance and has_mass_model(back)
    q = np.array([[0.3, -0.7], [-1.1, 2.0]])
    np.testing.assert_allclose(gravity_torques(back, q), [_by_hand(x) for x in q], rtol=1e-9, atol=1e-9)
    # without compliance there is nothing to weigh: the model file stands alone
    assert "gravity_urdf" not in model_to_toml(replace(calibrated, compliance={}))


def test_urdf_without_inertials_has_no_mass_model(tmp_path):
    path = tmp_path / "bare.urdf"
    text = URDF
    while "<inertial>" in text:
        a = text.index("<inertial>")
        text = text[:a] + text[text.index("</inertial>") + len("</inertial>"):]
    path.write_text(text)
    chain, info = chain_from_urdf_spec({"path": str(path), "base_link": "base", "tip_link": "tool",
                                        "joints": ["j1", "j2"]}, tmp_path, "test")
    assert not has_mass_model(RobotModel(chain=chain, urdf=info))


def test_model_file_masses_of_the_aubo():
    """The built-in AUBO-i5's model-file masses give finite torques, none about the vertical first axis."""
    model = load_model("aubo_i5")
    assert has_mass_model(model)
    tau = gravity_torques(model, np.zeros((1, model.chain.dof)))[0]
    assert tau.shape == (model.chain.dof,) and np.all(np.isfinite(tau))
    assert tau[0] == pytest.approx(0.0, abs=1e-9)  # joint 1's axis is vertical: gravity has no moment about it
