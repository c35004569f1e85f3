"""URDF input on real third-party models (example-robot-data's UR5 and Panda, with their meshes and
`package://` paths), against two references that read the URDF themselves: MuJoCo's own URDF
import and pinocchio (RNEA, ABA, CRBA and their analytical derivatives)."""

import os
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import mujoco
import numpy as np
import pytest

from warp_dmpc.core.errors import ModelFormatError
from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.jobs.check import TOLERANCES, compare_with_mujoco, random_states
from warp_dmpc.robots import RobotModel
from warp_dmpc.robots.urdf import resolve_uri, rpy_matrix

pin = pytest.importorskip("pinocchio", reason="the robots extra: pip install -e '.[robots]'")


def _example_robot_data() -> Path:
    """example-robot-data's description packages (the wheel is data only: no Python module)."""
    try:
        share = Path(metadata.distribution("example-robot-data").locate_file("cmeel.prefix/share/example-robot-data"))
    except metadata.PackageNotFoundError:
        pytest.skip("the robots extra: pip install -e '.[robots]'", allow_module_level=True)
    return share


SHARE = _example_robot_data()
UR5 = SHARE / "robots/ur_description/urdf/ur5_robot.urdf"
PANDA = SHARE / "robots/panda_description/urdf/panda.urdf"
ARMS = {"ur5": (UR5, "tool0"), "panda": (PANDA, "panda_hand_tcp")}


@pytest.fixture(scope="module")
def arms():
    return {name: RobotModel.from_mjcf(path, flange=flange) for name, (path, flange) in ARMS.items()}


@pytest.fixture(scope="module")
def dynamics(arms):
    return {name: ArmDynamics(robot, "cpu") for name, robot in arms.items()}


def _mujoco_urdf(path: Path) -> mujoco.MjModel:
    """MuJoCo's own import of the URDF, fixed links kept, geometry left out (its .dae meshes are not
    a format MuJoCo reads, and its `package://` paths do not open)."""
    import xml.etree.ElementTree as ET

    root = ET.parse(path).getroot()
    for link in root.findall("link"):
        for tag in ("visual", "collision"):
            for e in link.findall(tag):
                link.remove(e)
    ET.SubElement(ET.SubElement(root, "mujoco"), "compiler", fusestatic="false")
    return mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))


def _pinocchio(robot: RobotModel, path: Path):
    """pinocchio's model of the URDF, with the joints off the chain locked at 0 (a gripper's fingers)."""
    model = pin.buildModelFromUrdf(str(path))
    lock = [model.getJointId(name) for name in model.names[1:] if name not in robot.joint_names]
    if lock:
        model = pin.buildReducedModel(model, lock, pin.neutral(model))
    assert list(model.names[1:]) == list(robot.joint_names)
    return model, model.createData()


def test_a_urdf_reads_its_limits_flange_and_the_fingers_frozen(arms):
    ur5, panda = arms["ur5"], arms["panda"]
    assert ur5.n == 6 and panda.n == 7
    np.testing.assert_array_equal(ur5.torque_limit, [150, 150, 150, 28, 28, 28])
    np.testing.assert_array_equal(ur5.velocity_limit, [3.15, 3.15, 3.15, 3.2, 3.2, 3.2])
    np.testing.assert_array_equal(panda.joint_range[3], [-3.0718, -0.0698])
    assert ur5.flange_frame == "tool0" and ur5.flange_site == "flange" and ur5.link_names[ur5.flange_link] == "wrist_3_link"
    np.testing.assert_allclose(ur5.flange_pos, [0, 0.0823, 0], atol=1e-15)  # the URDF's tool0 origin
    np.testing.assert_allclose(panda.flange_pos, [0, 0, 0.107 + 0.1034], atol=1e-15)  # link8 + hand tcp
    assert any("panda_finger_joint1" in note and "frozen" in note for note in panda.notes)
    # the hand and both fingers are part of link 7; the masses are the URDF's to the last digit
    assert panda.total_mass == pytest.approx(sum([4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555,
                                                  0.735522, 0.73, 0.015, 0.015]), abs=1e-12)
    np.testing.assert_allclose(panda.home_q, [0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398])  # the SRDF's
    assert "SRDF" in ur5.notes[-1]  # the UR5 has none: a conditioned pose, in its ranges
    assert np.all((ur5.home_q > ur5.joint_range[:, 0]) & (ur5.home_q < ur5.joint_range[:, 1]))


@pytest.mark.parametrize("name", ARMS)
def test_the_written_mjcf_has_the_dynamics_of_mujocos_own_urdf_import(arms, name):
    """Mass matrix, bias forces and flange pose against MuJoCo reading the URDF itself (fingers free
    there, at 0 and at rest: the arm's rows are those of the frozen model), to round-off."""
    robot = arms[name]
    ours, theirs = robot.mjmodel(), _mujoco_urdf(ARMS[name][0])
    d_ours, d_theirs = mujoco.MjData(ours), mujoco.MjData(theirs)
    cols = np.array([theirs.joint(j).dofadr[0] for j in robot.joint_names])
    qadr = np.array([theirs.joint(j).qposadr[0] for j in robot.joint_names])
    body = mujoco.mj_name2id(theirs, mujoco.mjtObj.mjOBJ_BODY, robot.flange_frame)
    s = random_states(robot, 20, seed=3)
    for q, qd in zip(s["q"], s["qd"]):
        d_ours.qpos[:], d_ours.qvel[:] = q, qd
        d_theirs.qpos[:], d_theirs.qvel[:] = 0.0, 0.0
        d_theirs.qpos[qadr], d_theirs.qvel[cols] = q, qd
        for m, d in ((ours, d_ours), (theirs, d_theirs)):
            mujoco.mj_forward(m, d)
        full_ours, full_theirs = np.zeros((ours.nv, ours.nv)), np.zeros((theirs.nv, theirs.nv))
        mujoco.mj_fullM(ours, d_ours, full_ours)
        mujoco.mj_fullM(theirs, d_theirs, full_theirs)
        np.testing.assert_allclose(full_ours, full_theirs[np.ix_(cols, cols)], rtol=0, atol=1e-12)
        np.testing.assert_allclose(d_ours.qfrc_bias, d_theirs.qfrc_bias[cols], rtol=0, atol=1e-10)
        np.testing.assert_allclose(d_ours.site(robot.flange_site).xpos, d_theirs.xpos[body], rtol=0, atol=1e-12)
        np.testing.assert_allclose(d_ours.site(robot.flange_site).xmat, d_theirs.xmat[body], rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", ARMS)
def test_dmpc_check_on_the_urdf_keeps_the_shipped_models_tolerances(arms, name):
    report = compare_with_mujoco(arms[name], samples=50, seed=0)
    for quantity, error in report.errors.items():
        assert error < TOLERANCES[quantity], (quantity, error)


@pytest.mark.parametrize("name", ARMS)
def test_kernels_match_pinocchio_rnea_aba_crba(arms, dynamics, name):
    """Our kernels against pinocchio on the same URDF: joint damping is ours (pinocchio has none),
    so it is added to pinocchio's torques."""
    robot, dyn = arms[name], dynamics[name]
    model, data = _pinocchio(robot, ARMS[name][0])
    s = random_states(robot, 16, seed=5)
    mass = dyn.mass_matrix(s["q"])
    tau = dyn.inverse_dynamics(s["q"], s["qd"], s["qdd"])
    qdd = dyn.forward_dynamics(s["q"], s["qd"], s["tau"])
    for k in range(16):
        q, qd = s["q"][k], s["qd"][k]
        m_pin = pin.crba(model, data, q)
        m_pin = np.triu(m_pin) + np.triu(m_pin, 1).T
        np.testing.assert_allclose(mass[k], m_pin, rtol=0, atol=1e-12)
        np.testing.assert_allclose(tau[k], pin.rnea(model, data, q, qd, s["qdd"][k]) + robot.damping * qd,
                                   rtol=1e-11, atol=1e-10)
        np.testing.assert_allclose(qdd[k], pin.aba(model, data, q, qd, s["tau"][k] - robot.damping * qd),
                                   rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("name", ARMS)
def test_rollout_adjoints_match_pinoccios_analytical_derivatives(arms, dynamics, name, rng):
    """One explicit-damping Euler step, qd' = qd + dt qdd(q, qd, tau), q' = q + dt qd': our adjoints
    of a random seed against the step's Jacobian built from pinocchio's ABA derivatives."""
    robot, dyn = arms[name], dynamics[name]
    model, data = _pinocchio(robot, ARMS[name][0])
    K, n, dt = 6, robot.n, robot.timestep
    s = random_states(robot, K, seed=6)
    problem = dyn.rollout_problem(K, 1, implicit_damping=False)
    problem.forward(np.concatenate([s["q"], s["qd"]], 1), s["tau"][:, None])
    seed = np.zeros((K, 2, 2 * n))
    seed[:, 1] = rng.normal(0, 1, (K, 2 * n))
    g_x0, g_tau, _ = problem.backward(seed)
    eye = np.eye(n)
    for k in range(K):
        q, qd, tau = s["q"][k], s["qd"][k], s["tau"][k]
        pin.computeABADerivatives(model, data, q, qd, tau - robot.damping * qd)
        ddq_dq, minv = data.ddq_dq, np.triu(data.Minv) + np.triu(data.Minv, 1).T
        ddq_dv = data.ddq_dv - minv @ np.diag(robot.damping)  # the damping torque -D qd, through M^-1
        dqd_dx = np.hstack([dt * ddq_dq, eye + dt * ddq_dv])
        jac = np.vstack([np.hstack([eye, 0 * eye]) + dt * dqd_dx, dqd_dx])  # [2n, 2n]: x' over x
        jac_tau = np.vstack([dt * dt * minv, dt * minv])
        w = seed[k, 1]
        np.testing.assert_allclose(g_x0[k], w @ jac + seed[k, 0], rtol=1e-8, atol=1e-9 * np.abs(w @ jac).max())
        np.testing.assert_allclose(g_tau[k, 0], w @ jac_tau, rtol=1e-8, atol=1e-9 * np.abs(w @ jac_tau).max())


def test_package_paths_resolve_through_the_option_the_environment_and_the_urdfs_folders(tmp_path, monkeypatch):
    monkeypatch.delenv("ROS_PACKAGE_PATH", raising=False)
    urdf = tmp_path / "pkgs" / "my_arm_description" / "urdf" / "arm.urdf"
    assert resolve_uri("package://my_arm_description/meshes/a.stl", urdf) == \
        tmp_path / "pkgs" / "my_arm_description" / "meshes/a.stl"  # a folder above the URDF
    (tmp_path / "elsewhere" / "other_pkg").mkdir(parents=True)
    assert resolve_uri("package://other_pkg/m.stl", urdf, str(tmp_path / "elsewhere")) == \
        tmp_path / "elsewhere" / "other_pkg" / "m.stl"
    monkeypatch.setenv("ROS_PACKAGE_PATH", str(tmp_path / "elsewhere"))
    assert resolve_uri("package://other_pkg/m.stl", urdf) == tmp_path / "elsewhere" / "other_pkg" / "m.stl"
    with pytest.raises(ModelFormatError, match=r"package 'missing_pkg' .*--package-path or ROS_PACKAGE_PATH"):
        resolve_uri("package://missing_pkg/m.stl", urdf, str(tmp_path / "nowhere"))
    assert resolve_uri("meshes/b.stl", urdf) == urdf.parent / "meshes/b.stl"


def test_rpy_is_urdfs_fixed_axis_xyz():
    r, p, y = 0.3, -0.7, 1.1
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    np.testing.assert_allclose(rpy_matrix((r, p, y)), rz @ ry @ rx, atol=1e-15)
    np.testing.assert_allclose(rpy_matrix((r, p, y)), pin.rpy.rpyToMatrix(r, p, y), atol=1e-15)


def _urdf(tmp_path, body: str, name: str = "bad.urdf") -> Path:
    path = tmp_path / name
    link = '<link name="{0}"><inertial><mass value="1"/><inertia ixx="0.1" iyy="0.1" izz="0.1"/></inertial></link>'
    links = "".join(link.format(n) for n in ("base", "a", "b", "c"))
    path.write_text(f'<robot name="bad">{links}{body}</robot>')
    return path


def _joint(name, kind, parent, child):
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="10" velocity="1"/></joint>')


@pytest.mark.parametrize("joints, message", [
    ([("j1", "floating", "base", "a"), ("j2", "revolute", "a", "b"), ("j3", "revolute", "b", "c")], "floating"),
    ([("j1", "revolute", "base", "a"), ("j2", "revolute", "a", "b"), ("j3", "revolute", "a", "c")],
     "branches at link 'a'"),
    ([("j1", "revolute", "base", "a"), ("j2", "prismatic", "a", "b"), ("j3", "revolute", "b", "c")], "prismatic"),
    ([("j1", "revolute", "base", "a"), ("j2", "revolute", "a", "b"), ("j3", "revolute", "b", "nowhere")],
     "does not define"),
])
def test_what_cannot_be_modelled_is_refused_naming_it(tmp_path, joints, message):
    path = _urdf(tmp_path, "".join(_joint(*j) for j in joints))
    with pytest.raises(ModelFormatError, match=message):
        RobotModel.from_mjcf(path)


def test_a_branch_loads_with_the_flange_named_and_the_other_side_frozen(tmp_path):
    path = _urdf(tmp_path, "".join(_joint(*j) for j in [("j1", "revolute", "base", "a"), ("j2", "revolute", "a", "b"),
                                                         ("j3", "revolute", "a", "c")]))
    robot = RobotModel.from_mjcf(path, flange="c")
    assert robot.joint_names == ("j1", "j3") and any("'j2'" in note for note in robot.notes)
    with pytest.raises(ModelFormatError, match=r"no link named 'tool'.*base, a, b, c"):
        RobotModel.from_mjcf(path, flange="tool")


def test_cli_check_on_the_urdf_and_its_bad_input(tmp_path):
    """`dmpc check` on the UR5's URDF passes; a missing package and an unknown flange are one line, exit 2."""
    env = {**os.environ, "ROS_PACKAGE_PATH": ""}
    dmpc = [sys.executable, "-m", "warp_dmpc.cli"]
    ok = subprocess.run([*dmpc, "check", str(UR5), "--flange", "tool0", "--samples", "20"], capture_output=True,
                        text=True, env=env, timeout=600)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert "ur5_robot" in ok.stdout and "tool0" in ok.stdout
    bad = subprocess.run([*dmpc, "check", str(UR5), "--flange", "gripper"], capture_output=True, text=True, env=env,
                         timeout=600)
    assert bad.returncode == 2 and "no link named 'gripper'" in bad.stderr and "tool0" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1
    moved = tmp_path / "ur5_robot.urdf"  # out of its package: package://example-robot-data resolves nowhere
    moved.write_text(UR5.read_text())
    lost = subprocess.run([*dmpc, "check", str(moved), "--package-path", str(tmp_path)], capture_output=True,
                          text=True, env=env, timeout=600)
    assert lost.returncode == 2 and len(lost.stderr.strip().splitlines()) == 1
    assert "package 'example-robot-data'" in lost.stderr and "--package-path" in lost.stderr
    found = subprocess.run([*dmpc, "check", str(moved), "--package-path", str(SHARE.parent), "--samples", "5"],
                           capture_output=True, text=True, env=env, timeout=600)
    assert found.returncode == 0, found.stderr


def _dmpc(*args, env=None):
    return subprocess.run([sys.executable, "-m", "warp_dmpc.cli", *args], capture_output=True, text=True,
                          env=env, timeout=900)


@pytest.mark.slow
def test_the_flange_travels_with_the_dataset_and_the_checkpoint(tmp_path):
    """generate on the UR5's URDF with --flange tool0; train from the dataset alone (its carried MJCF
    and flange); evaluate with the checkpoint and the URDF, no --flange: the checkpoint's tool0. A
    --flange other than the checkpoint's is refused, one line, exit 2."""
    from warp_dmpc.datasets import open_dataset
    from warp_dmpc.learn.checkpoint import load_checkpoint
    from warp_dmpc.robots import dataset_robot

    data, run = tmp_path / "ur5.zarr", tmp_path / "train"
    made = _dmpc("generate", "--robot", str(UR5), "--flange", "tool0", "--scenarios", "a", "--episodes", "2",
                 "--max-duration", "0.3", "--out", str(data))
    assert made.returncode == 0, made.stderr
    with open_dataset(str(data)) as ds:
        assert (ds.attrs["robot"], ds.attrs["flange"], ds.attrs["flange_site"]) == ("ur5_robot", "tool0", "flange")
        carried = dataset_robot(ds)
    direct = RobotModel.from_mjcf(UR5, flange="tool0")
    assert carried.flange_frame == "tool0" and carried.mjcf_sha256 == direct.mjcf_sha256
    np.testing.assert_array_equal(carried.flange_pos, direct.flange_pos)
    trained = _dmpc("train", str(data), "--out", str(run), "--epochs", "1", "--no-constants", "--value-rounds", "0")
    assert trained.returncode == 0, trained.stderr
    assert load_checkpoint(run / "fhat.ckpt").meta["flange"] == "tool0"
    evaluated = _dmpc("evaluate", "--robot", str(UR5), "--checkpoint", str(run / "fhat.ckpt"), "--scenarios", "a",
                      "--controllers", "adaptive", "--max-duration", "0.3", "--out", str(tmp_path / "eval"))
    assert evaluated.returncode == 0, evaluated.stderr
    other = _dmpc("evaluate", "--robot", str(UR5), "--flange", "wrist_3_link", "--checkpoint", str(run / "fhat.ckpt"),
                  "--scenarios", "a", "--controllers", "adaptive", "--max-duration", "0.3", "--out", str(tmp_path / "x"))
    lines = [line for line in other.stderr.splitlines() if line.strip()]
    assert other.returncode == 2 and len(lines) == 1 and "trained for flange 'tool0'" in lines[0], other.stderr
