"""Self-collision of candidate poses (identification/collision.py): against sphere distances worked by hand on
a planar arm, joint matching, clear errors, and the design's candidate filter with AUBO's URDF."""

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from calib.errors import InputError
from calib.robots.urdf import load_self_collision

R = 0.1  # sphere radius of every body, m
ARM = f"""<?xml version="1.0"?>
<robot name="arm3">
  <link name="base"><collision><geometry><sphere radius="{R}"/></geometry></collision></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><origin xyz="0 0 0.1"/>
    <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <link name="l1"><collision><origin xyz="0.15 0 0"/><geometry><sphere radius="{R}"/></geometry></collision></link>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0.3 0 0"/>
    <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <link name="l2"><collision><origin xyz="0.15 0 0"/><geometry><sphere radius="{R}"/></geometry></collision></link>
  <joint name="j3" type="revolute"><parent link="l2"/><child link="l3"/><origin xyz="0.3 0 0"/>
    <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <link name="l3"><collision><origin xyz="0.15 0 0"/><geometry><sphere radius="{R}"/></geometry></collision></link>
</robot>
"""
AUBO_URDF = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "aubo_i5_official" / "aubo_i5.urdf"


@pytest.fixture
def arm(tmp_path):
    path = tmp_path / "arm.urdf"
    path.write_text(ARM)
    return path


def sphere_centres(q):
    """(n, 4, 3) centres of the base and link spheres of the planar arm, by hand."""
    out = np.zeros((len(q), 4, 3))
    for i, (a, b, c) in enumerate(q):
        u = lambda t: np.array([math.cos(t), math.sin(t), 0.0])  # noqa: E731
        j1 = np.array([0.0, 0.0, 0.1])
        j2 = j1 + 0.3 * u(a)
        j3 = j2 + 0.3 * u(a + b)
        out[i] = [np.zeros(3), j1 + 0.15 * u(a), j2 + 0.15 * u(a + b), j3 + 0.15 * u(a + b + c)]
    return out


@pytest.mark.parametrize("margin", [0.0, 0.02])
def test_free_poses_match_sphere_distances_by_hand(arm, margin):
    sc = load_self_collision(arm, ["j1", "j2", "j3"], margin=margin)
    assert sc.pairs == 3  # base-l2, base-l3, l1-l3: the pairs on adjacent joints are left out
    q = np.random.default_rng(0).uniform(-3, 3, size=(400, 3))
    c = sphere_centres(q)
    d = lambda i, j: np.linalg.norm(c[:, i] - c[:, j], axis=1)  # noqa: E731
    expected = (d(0, 2) >= 2 * R + margin) & (d(0, 3) >= 2 * R + margin) & (d(1, 3) >= 2 * R + margin)
    near = np.isclose(np.minimum.reduce([d(0, 2), d(0, 3), d(1, 3)]), 2 * R + margin, atol=1e-6)
    got = sc.free(q)
    assert np.array_equal(got[~near], expected[~near])
    assert 0.1 < 1 - expected.mean() < 0.9  # a real test: many poses collide, most do not


def test_adjacent_bodies_touching_at_a_joint_do_not_count(arm):
    sc = load_self_collision(arm, ["j1", "j2", "j3"], margin=0.0)
    # q2 = 3 rad folds link 2 back over link 1: their spheres overlap (adjacent, ignored), no other pair is near
    c = sphere_centres(np.array([[0.0, 3.0, 1.5]]))[0]
    assert np.linalg.norm(c[1] - c[2]) < 2 * R
    assert sc.free(np.array([[0.0, 3.0, 1.5]]))[0] == (min(np.linalg.norm(c[0] - c[2]), np.linalg.norm(c[0] - c[3]),
                                                            np.linalg.norm(c[1] - c[3])) >= 2 * R)


def test_joints_are_matched_by_name_then_by_order(arm):
    q = np.array([[0.2, 2.8, 0.0], [0.0, 0.5, 0.5]])
    by_name = load_self_collision(arm, ["j3", "j2", "j1"]).free(q[:, ::-1])
    by_order = load_self_collision(arm, ["a", "b", "c"]).free(q)
    assert np.array_equal(by_name, by_order)
    expected = r"arm\.urdf: its joints \(j1, j2, j3\) do not match.*: a not found, and it has 3 one-axis joints, not 2"
    with pytest.raises(InputError, match=expected):
        load_self_collision(arm, ["a", "j2"])


def test_bad_collision_files_are_one_line_errors(tmp_path, arm):
    with pytest.raises(InputError, match="missing file"):
        load_self_collision(tmp_path / "none.urdf", ["j1"])
    meshes = tmp_path / "meshes.urdf"
    meshes.write_text(ARM.replace(f'<sphere radius="{R}"/>', '<mesh filename="package://nowhere/link.stl"/>'))
    with pytest.raises(InputError, match=r"meshes\.urdf: cannot load its collision geometry.*--collision-packages"):
        load_self_collision(meshes, ["j1", "j2", "j3"])
    with pytest.raises(InputError, match="margin"):
        load_self_collision(arm, ["j1", "j2", "j3"], margin=-1.0)


def test_what_the_urdf_parser_says_becomes_the_one_line_error(tmp_path, capfd):
    # urdfdom writes its errors to the process's stderr and may parse on past an element it could not read
    box = tmp_path / "box.urdf"
    box.write_text(ARM.replace(f'<sphere radius="{R}"/>', '<box size="1 1"/>'))
    with pytest.raises(InputError, match=r"box\.urdf: the URDF parser could not read all of it \(Parser found 2 elements"):
        load_self_collision(box, ["j1", "j2", "j3"])
    broken = tmp_path / "broken.urdf"
    broken.write_text('<robot name="x"><link name="a"></robot>\n')
    with pytest.raises(InputError, match=r"broken\.urdf: the URDF parser could not read it \(.*MISMATCHED"):
        load_self_collision(broken, ["j1"])
    assert capfd.readouterr().err == ""  # nothing of it left on the terminal


def test_design_rejects_self_colliding_candidates_of_the_aubo_i5(tmp_path):
    if not AUBO_URDF.is_file():
        pytest.skip(f"AUBO URDF not found at {AUBO_URDF} (shared datasets folder missing)")
    from calib.cli import main

    # AUBO's collision meshes are not shipped: the same URDF with a 50 mm sphere at each link origin instead
    urdf = tmp_path / "aubo_spheres.urdf"
    urdf.write_text(re.sub(r"<mesh [^>]*/>", '<sphere radius="0.05"/>', AUBO_URDF.read_text()))
    with pytest.raises(InputError, match="cannot load its collision geometry"):
        load_self_collision(AUBO_URDF, [f"j{k}" for k in range(1, 7)])
    out = tmp_path / "design"
    assert main(["design", "aubo_i5", "--poses", "8", "--candidates", "300", "--collision", str(urdf),
                 "--collision-margin-mm", "20", "--out", str(out)]) == 0
    d = json.loads((out / "design.json").read_text())
    assert d["candidates"]["rejected"]["collision"] > 0
    assert d["candidates"]["workspace"]["collision"]["margin_m"] == pytest.approx(0.02)
    rows = (out / "poses.csv").read_text().splitlines()[1:]
    q = np.radians([[float(v) for v in r.split(",")[1:]] for r in rows])
    assert len(q) == 8 and load_self_collision(urdf, [f"j{k}" for k in range(1, 7)], margin=0.02).free(q).all()


@pytest.mark.parametrize("edit, words", [
    (lambda t: t.replace(f'<sphere radius="{R}"/></geometry></collision></link>\n</robot>',
                         '<sphere radius="-0.04"/></geometry></collision></link>\n</robot>'),
     "a sphere of size -0.04 m: shapes need positive sizes"),
    (lambda t: t.replace('<joint name="j3" type="revolute">', '<joint name="j3" type="prismatic">'),
     "the joint matched to j3 is prismatic (JointModelPZ), the model's is revolute"),
    (lambda t: t.split('  <joint name="j2"')[0] + "</robot>\n", "no two collision bodies that can meet"),
])
def test_a_collision_model_that_checks_nothing_or_another_robot_is_refused(tmp_path, edit, words):
    # sweep 8: a negative radius rejected no candidate, a prismatic j3 was matched to a revolute one by name,
    # and a URDF whose bodies only sit on neighbouring links was accepted with 0 pairs
    path = tmp_path / "arm.urdf"
    path.write_text(edit(ARM))
    names = ["j1", "j2", "j3"] if "j3" in path.read_text() else ["j1"]
    with pytest.raises(InputError, match=re.escape(words)):
        load_self_collision(path, names, prismatic=[False] * len(names))


@pytest.mark.parametrize("robot", ["ur5", "abb_irb120", "aubo_i5_paper"])
def test_another_robots_urdf_is_refused_for_collision(tmp_path, robot):
    # sweep 10: the UR5, the IRB 120 and the paper's AUBO-i5 (joint 3 turning the other way) were checked with
    # AUBO's collision URDF, joints mapped in order: a pose 15.5 mm into collision passed as 11.7 mm clear
    if not AUBO_URDF.is_file():
        pytest.skip(f"AUBO URDF not found at {AUBO_URDF} (shared datasets folder missing)")
    from calib.robots.model_file import load_model

    urdf = tmp_path / "aubo_spheres.urdf"
    urdf.write_text(re.sub(r"<mesh [^>]*/>", '<sphere radius="0.05"/>', AUBO_URDF.read_text()))
    names = [f"j{k}" for k in range(1, 7)]
    assert load_self_collision(urdf, names, chain=load_model("aubo_i5").chain)  # its own robot: accepted
    with pytest.raises(InputError, match="the axes of the joints matched to j2 and j3 are 180 deg and 408 mm apart"):
        load_self_collision(urdf, names, chain=load_model(robot).chain)


def test_bodies_no_chain_joint_moves_apart_are_not_checked(tmp_path, arm):
    # sweep 11: TIAGo's two gripper fingers, off the chain and held at 0 m (below their 2 mm limit), always
    # collided: every candidate of 8.4 million was rejected after 2 minutes
    fingers = "".join(f"""
  <joint name="f{k}" type="prismatic"><parent link="l3"/><child link="finger{k}"/><origin xyz="0.3 0 0"/>
    <axis xyz="0 {s} 0"/><limit lower="0.002" upper="0.04" effort="1" velocity="1"/></joint>
  <link name="finger{k}"><collision><geometry><sphere radius="0.02"/></geometry></collision></link>"""
                      for k, s in ((1, 1), (2, -1)))
    path = tmp_path / "gripper.urdf"
    path.write_text(ARM.replace("</robot>", fingers + "\n</robot>"))
    sc = load_self_collision(path, ["j1", "j2", "j3"])
    objects = sc.geometry.geometryObjects
    checked = {frozenset((objects[p.first].name, objects[p.second].name)) for p in sc.geometry.collisionPairs}
    assert not any(all("finger" in name for name in pair) for pair in checked)  # the fingers' own pair: dropped
    assert any(any("finger" in name for name in pair) for pair in checked)  # a finger against the arm: checked
    q = np.random.default_rng(2).uniform(-3, 3, (200, 3))
    plain = load_self_collision(arm, ["j1", "j2", "j3"]).free(q)
    assert sc.free(q)[plain].mean() > 0.5  # poses the arm alone allows are not all rejected


def test_a_continuous_joint_is_named_as_such(tmp_path):
    # sweep 11: "arm_7_joint not found, and it has 13 one-axis joints" for a joint that is in the URDF,
    # continuous (two coordinates in Pinocchio)
    path = tmp_path / "cont.urdf"
    path.write_text(ARM.replace('<joint name="j3" type="revolute">', '<joint name="j3" type="continuous">'))
    with pytest.raises(InputError, match="joint j3 is continuous in the URDF"):
        load_self_collision(path, ["j1", "j2", "j3"])


def test_an_empty_or_missing_mesh_is_named(tmp_path):
    # sweep 10: "cannot load its collision geometry (From file: /project/src/mesh_loader/assimp.cpp)"
    (tmp_path / "pkg" / "meshes").mkdir(parents=True)
    (tmp_path / "pkg" / "meshes" / "l1.stl").write_bytes(b"")
    text = ARM.replace(f'<collision><origin xyz="0.15 0 0"/><geometry><sphere radius="{R}"/></geometry></collision>',
                       '<collision><geometry><mesh filename="package://pkg/meshes/l1.stl"/></geometry></collision>', 1)
    path = tmp_path / "mesh.urdf"
    path.write_text(text)
    with pytest.raises(InputError, match="mesh package://pkg/meshes/l1.stl: empty"):
        load_self_collision(path, ["j1", "j2", "j3"], package_dirs=[tmp_path])
    with pytest.raises(InputError, match="mesh package://pkg/meshes/l1.stl: missing"):
        load_self_collision(path, ["j1", "j2", "j3"], package_dirs=[tmp_path / "elsewhere"])
