"""corrigible's kinematics checked against an independent implementation:
PyBullet's forward kinematics, link frames and Jacobian, on the Panda and the
KUKA iiwa shipped with pybullet_data.

getLinkState's URDF-frame outputs ([4], [5]) carry float32 rounding (a few
1e-8 m, a few 1e-7 rad), so they are compared at 1e-6; the same frames rebuilt
in double precision from the CoM pose and the local inertial frame are compared
at 1e-12.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import corrigible
import numpy as np
import pytest
from corrigible.errors import UnreachableError

p = pytest.importorskip("pybullet")
pybullet_data = pytest.importorskip("pybullet_data")

ARMS = {
    "panda": ("franka_panda/panda.urdf", "panda_grasptarget"),
    "kuka": ("kuka_iiwa/model.urdf", "lbr_iiwa_link_7"),
}
N_FK = 1000
N_JACOBIAN = 200
N_IK = 100
SEED = 20240611

POS_TOL = 1e-6
ROT_TOL = 1e-6
JAC_TOL = 1e-6
IK_TOL = 1e-4


@dataclass
class Arm:
    name: str
    robot: corrigible.Robot
    client: int
    body: int
    ee_index: int
    joint_index: list  # PyBullet joint index of each chain joint, in chain order
    link_index: dict  # link name -> PyBullet link index (child link of that joint)
    movable: list  # PyBullet indices of every non-fixed joint (calculateJacobian's columns)
    limits: np.ndarray
    configs: np.ndarray = field(repr=False)

    def set_q(self, q) -> None:
        for j, v in zip(self.joint_index, q):
            p.resetJointState(self.body, j, float(v), physicsClientId=self.client)

    def frame(self, link: int):
        """World position and rotation matrix of the URDF frame of `link`."""
        s = p.getLinkState(
            self.body, link, computeForwardKinematics=True, physicsClientId=self.client
        )
        return np.array(s[4]), quat_to_matrix(s[5])

    def random_q(self, rng, n: int) -> np.ndarray:
        return rng.uniform(self.limits[:, 0], self.limits[:, 1], size=(n, len(self.limits)))


def quat_to_matrix(quat) -> np.ndarray:
    return np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)


def rotation_error(a: np.ndarray, b: np.ndarray) -> float:
    """||a - b||_F / sqrt(2): the angle between two close rotations (rad)."""
    return float(np.linalg.norm(a - b) / np.sqrt(2.0))


def frame_double(arm: Arm, link: int):
    """The URDF frame of `link` (origin, rotation) rebuilt in double precision
    from the CoM pose and the local inertial frame: getLinkState's [4] and [5]
    carry float32 rounding (a few 1e-8 m, a few 1e-7 rad)."""
    s = p.getLinkState(arm.body, link, computeForwardKinematics=True, physicsClientId=arm.client)
    r_com, r_inertial = quat_to_matrix(s[1]), quat_to_matrix(s[3])
    return np.array(s[0]) - r_com @ r_inertial.T @ np.array(s[2]), r_com @ r_inertial.T


@pytest.fixture(scope="module")
def bullet():
    client = p.connect(p.DIRECT)
    p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=client)
    yield client
    p.disconnect(physicsClientId=client)


@pytest.fixture(scope="module", params=sorted(ARMS))
def arm(request, bullet) -> Arm:
    urdf, ee_link = ARMS[request.param]
    robot = corrigible.Robot.from_urdf(urdf, ee_link)
    path = f"{pybullet_data.getDataPath()}/{urdf}"
    body = p.loadURDF(path, [0, 0, 0], [0, 0, 0, 1], useFixedBase=True, physicsClientId=bullet)
    joint_by_name, link_index, movable = {}, {}, []
    for i in range(p.getNumJoints(body, physicsClientId=bullet)):
        info = p.getJointInfo(body, i, physicsClientId=bullet)
        joint_by_name[info[1].decode()] = i
        link_index[info[12].decode()] = i
        if info[2] != p.JOINT_FIXED:
            movable.append(i)
    joint_index = [joint_by_name[n] for n in robot.joint_names]
    # Every joint, the chain's and the others (the Panda's fingers), starts at 0.
    for i in range(p.getNumJoints(body, physicsClientId=bullet)):
        p.resetJointState(body, i, 0.0, physicsClientId=bullet)
    limits = np.asarray(robot.joint_limits())
    rng = np.random.default_rng(SEED + len(request.param))
    arm = Arm(
        request.param,
        robot,
        bullet,
        body,
        link_index[ee_link],
        joint_index,
        link_index,
        movable,
        limits,
        configs=np.empty((0, len(limits))),
    )
    arm.configs = arm.random_q(rng, N_FK)
    return arm


# ---------------------------------------------------------------- structure


def test_chain_matches_pybullet_joints(arm: Arm):
    """Same revolute joints, in parent-to-child order, with the same limits."""
    robot = arm.robot
    assert robot.dof == 7
    assert len(robot.joint_names) == 7
    assert arm.joint_index == sorted(arm.joint_index)
    limits = arm.limits
    assert limits.shape == (7, 2)
    for k, j in enumerate(arm.joint_index):
        info = p.getJointInfo(arm.body, j, physicsClientId=arm.client)
        assert info[2] == p.JOINT_REVOLUTE
        np.testing.assert_allclose(limits[k], [info[8], info[9]], atol=1e-9)
    names = robot.link_names
    assert names[-1] == ARMS[arm.name][1]
    # The root is the base, which PyBullet does not list as a link index.
    assert names[0] not in arm.link_index
    assert all(n in arm.link_index for n in names[1:])


# ---------------------------------------------------------------- forward kinematics


def test_fk_and_ee_pose_match_pybullet(arm: Arm):
    robot = arm.robot
    max_pos = max_pos_pose = max_rot = max_dbl = 0.0
    for q in arm.configs:
        arm.set_q(q)
        p_ref, r_ref = arm.frame(arm.ee_index)
        pos = robot.fk(q)
        pos2, rot = robot.ee_pose(q)
        assert pos.shape == (3,) and pos2.shape == (3,) and rot.shape == (3, 3)
        max_pos = max(max_pos, float(np.max(np.abs(pos - p_ref))))
        max_pos_pose = max(max_pos_pose, float(np.max(np.abs(pos2 - p_ref))))
        max_rot = max(max_rot, rotation_error(rot, r_ref))
        p_dbl, r_dbl = frame_double(arm, arm.ee_index)
        max_dbl = max(max_dbl, float(np.max(np.abs(pos - p_dbl))), rotation_error(rot, r_dbl))
    assert max_dbl < 1e-12, f"error vs the double-precision PyBullet frame {max_dbl:.3e}"
    assert max_pos < POS_TOL, f"fk position error {max_pos:.3e} m"
    assert max_pos_pose < POS_TOL, f"ee_pose position error {max_pos_pose:.3e} m"
    assert max_rot < ROT_TOL, f"ee_pose rotation error {max_rot:.3e} rad"


def test_ee_pose_rotation_is_orthonormal(arm: Arm):
    for q in arm.configs[:100]:
        _, rot = arm.robot.ee_pose(q)
        np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)
        assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-12)


def test_link_positions_match_pybullet(arm: Arm):
    robot = arm.robot
    names = robot.link_names
    indices = [arm.link_index.get(n) for n in names]
    worst = worst_dbl = 0.0
    for q in arm.configs:
        arm.set_q(q)
        pos = robot.link_positions(q)
        assert pos.shape == (len(names), 3)
        # Loaded with useFixedBase at the origin, so the root link frame is the origin.
        np.testing.assert_allclose(pos[0], 0.0, atol=1e-12)
        for k, idx in enumerate(indices):
            if idx is None:
                continue
            ref, _ = arm.frame(idx)
            worst = max(worst, float(np.max(np.abs(pos[k] - ref))))
            worst_dbl = max(worst_dbl, float(np.max(np.abs(pos[k] - frame_double(arm, idx)[0]))))
        # The last link is the end effector.
        np.testing.assert_allclose(pos[-1], robot.fk(q), atol=1e-12)
    assert worst < POS_TOL, f"link position error {worst:.3e} m"
    assert worst_dbl < 1e-12, f"link position error vs double-precision frames {worst_dbl:.3e} m"


# ---------------------------------------------------------------- Jacobian


def pybullet_jacobian(arm: Arm, q, link: int | None = None) -> np.ndarray:
    """PyBullet's 6 x n Jacobian of the origin of `link`'s URDF frame (the EE by
    default), all movable joints as columns.

    PyBullet documents calculateJacobian's localPosition as measured from the
    link's centre of mass, but pybullet 3.2.7 measures it from the URDF link
    frame: localPosition = 0 is the frame origin, and passing the CoM-relative
    offset R_com^T (p_frame - p_com) is off by the CoM offset (2 cm on the iiwa's
    link 7). test_pybullet_jacobian_convention pins this down with finite
    differences of PyBullet's own frames, so the reference is checked too.
    """
    arm.set_q(q)
    link = arm.ee_index if link is None else link
    # calculateJacobian wants every movable joint (the Panda's fingers too).
    all_q = [p.getJointState(arm.body, j, physicsClientId=arm.client)[0] for j in arm.movable]
    zeros = [0.0] * len(arm.movable)
    lin, ang = p.calculateJacobian(
        arm.body, link, [0.0, 0.0, 0.0], all_q, zeros, zeros, physicsClientId=arm.client
    )
    full = np.vstack([np.array(lin), np.array(ang)])
    assert full.shape == (6, len(arm.movable))
    return full


def chain_columns(arm: Arm, full: np.ndarray) -> np.ndarray:
    return full[:, [arm.movable.index(j) for j in arm.joint_index]]


def test_pybullet_jacobian_convention(arm: Arm):
    """The reference itself: PyBullet's Jacobian with localPosition 0 is the
    derivative of PyBullet's own link frame origin (not of the CoM)."""
    h = 1e-6
    links = sorted({arm.ee_index, arm.joint_index[3], arm.joint_index[-1]})
    for q in arm.configs[:5]:
        full_q = np.zeros(len(arm.movable))
        for j, v in zip(arm.joint_index, q):
            full_q[arm.movable.index(j)] = v
        for link in links:
            jac = pybullet_jacobian(arm, q, link)[:3]
            fd = np.zeros_like(jac)
            for col, j in enumerate(arm.movable):
                for sign in (1.0, -1.0):
                    p.resetJointState(
                        arm.body, j, full_q[col] + sign * h, physicsClientId=arm.client
                    )
                    fd[:, col] += sign * frame_double(arm, link)[0] / (2 * h)
                p.resetJointState(arm.body, j, full_q[col], physicsClientId=arm.client)
            np.testing.assert_allclose(jac, fd, atol=1e-8)


def test_jacobian_matches_pybullet(arm: Arm):
    worst_lin = worst_ang = 0.0
    for q in arm.configs[:N_JACOBIAN]:
        jac = arm.robot.jacobian(q)
        assert jac.shape == (6, arm.robot.dof)
        ref = chain_columns(arm, pybullet_jacobian(arm, q))
        worst_lin = max(worst_lin, float(np.max(np.abs(jac[:3] - ref[:3]))))
        worst_ang = max(worst_ang, float(np.max(np.abs(jac[3:] - ref[3:]))))
    assert worst_lin < JAC_TOL, f"linear Jacobian error {worst_lin:.3e}"
    assert worst_ang < JAC_TOL, f"angular Jacobian error {worst_ang:.3e}"


def test_jacobian_matches_finite_differences(arm: Arm):
    robot = arm.robot
    h = 1e-6
    worst_lin = worst_ang = 0.0
    for q in arm.configs[:N_JACOBIAN]:
        jac = robot.jacobian(q)
        for i in range(robot.dof):
            dq = np.zeros(robot.dof)
            dq[i] = h
            lin = (robot.fk(q + dq) - robot.fk(q - dq)) / (2 * h)
            worst_lin = max(worst_lin, float(np.max(np.abs(lin - jac[:3, i]))))
            # Angular velocity from dR R^T, a skew matrix [w]x.
            _, r_plus = robot.ee_pose(q + dq)
            _, r_minus = robot.ee_pose(q - dq)
            _, r0 = robot.ee_pose(q)
            w = (r_plus - r_minus) / (2 * h) @ r0.T
            ang = np.array([w[2, 1] - w[1, 2], w[0, 2] - w[2, 0], w[1, 0] - w[0, 1]]) / 2
            worst_ang = max(worst_ang, float(np.max(np.abs(ang - jac[3:, i]))))
    assert worst_lin < JAC_TOL, f"linear Jacobian vs finite differences {worst_lin:.3e}"
    assert worst_ang < JAC_TOL, f"angular Jacobian vs finite differences {worst_ang:.3e}"


# ---------------------------------------------------------------- inverse kinematics


def ik_cases(arm: Arm, salt: int):
    rng = np.random.default_rng(SEED + salt)
    lo, hi = arm.limits[:, 0], arm.limits[:, 1]
    for q in arm.random_q(rng, N_IK):
        seed = np.clip(q + rng.uniform(-0.2, 0.2, size=q.shape), lo, hi)
        yield q, seed


def assert_within_limits(arm: Arm, q) -> None:
    lo, hi = arm.limits[:, 0], arm.limits[:, 1]
    assert np.all(q >= lo - 1e-12) and np.all(q <= hi + 1e-12), f"{q} outside {arm.limits}"


def test_ik_position_round_trip(arm: Arm):
    robot = arm.robot
    solved = 0
    worst = worst_bullet = 0.0
    for q, seed in ik_cases(arm, 1):
        target = robot.fk(q)
        sol = robot.ik(target, seed=seed)
        assert sol.shape == (robot.dof,)
        assert np.all(np.isfinite(sol))
        assert_within_limits(arm, sol)
        worst = max(worst, float(np.linalg.norm(robot.fk(sol) - target)))
        # Independent check: the answer put into PyBullet reaches the target too.
        arm.set_q(sol)
        p_ref, _ = arm.frame(arm.ee_index)
        worst_bullet = max(worst_bullet, float(np.linalg.norm(p_ref - target)))
        solved += 1
    assert solved == N_IK
    assert worst < IK_TOL, f"IK position error {worst:.3e} m"
    assert worst_bullet < IK_TOL, f"IK position error in PyBullet {worst_bullet:.3e} m"


def test_ik_pose_round_trip(arm: Arm):
    robot = arm.robot
    solved = 0
    worst_pos = worst_rot = worst_bullet_pos = worst_bullet_rot = 0.0
    for q, seed in ik_cases(arm, 2):
        target, rot = robot.ee_pose(q)
        sol = robot.ik(target, seed=seed, orientation=rot)
        assert sol.shape == (robot.dof,)
        assert_within_limits(arm, sol)
        pos, r_sol = robot.ee_pose(sol)
        worst_pos = max(worst_pos, float(np.linalg.norm(pos - target)))
        worst_rot = max(worst_rot, rotation_error(r_sol, rot))
        arm.set_q(sol)
        p_ref, r_ref = arm.frame(arm.ee_index)
        worst_bullet_pos = max(worst_bullet_pos, float(np.linalg.norm(p_ref - target)))
        worst_bullet_rot = max(worst_bullet_rot, rotation_error(r_ref, rot))
        solved += 1
    assert solved == N_IK
    assert worst_pos < IK_TOL, f"IK position error {worst_pos:.3e} m"
    assert worst_bullet_pos < IK_TOL, f"IK position error in PyBullet {worst_bullet_pos:.3e} m"
    # The default orientation tolerance is 1e-4 rad.
    assert worst_rot < 1e-3, f"IK orientation error {worst_rot:.3e} rad"
    assert worst_bullet_rot < 1e-3, f"IK orientation error in PyBullet {worst_bullet_rot:.3e}"


def test_ik_is_deterministic(arm: Arm):
    q, seed = next(ik_cases(arm, 3))
    target = arm.robot.fk(q)
    np.testing.assert_array_equal(arm.robot.ik(target, seed), arm.robot.ik(target, seed))


def test_ik_unreachable_target_raises(arm: Arm):
    robot = arm.robot
    seed = np.clip(np.zeros(robot.dof), arm.limits[:, 0], arm.limits[:, 1])
    with pytest.raises(UnreachableError) as info:
        robot.ik([5.0, 0.0, 0.5], seed=seed)
    assert "unreachable" in str(info.value)
    assert isinstance(info.value, corrigible.Error)
    with pytest.raises(UnreachableError):
        robot.ik([0.0, 5.0, 0.5], seed=seed, orientation=np.eye(3))
