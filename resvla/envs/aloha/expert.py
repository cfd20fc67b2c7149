"""The scripted bimanual expert: ACT's recipe (waypoints in a mocap env, recorded as joint positions, replayed
in the joint env), re-planned on the objects' live poses and working under MuJoCo 3.

ACT's `scripted_policy.py` plans every waypoint once, from the first frame, and needs MuJoCo 2.3.7: under
MuJoCo 3.3 it succeeded on 1/10 (transfer cube) and 0/10 (insertion) seeds here (docs/aloha.md). Two causes,
measured: the scenes' welds give no `relpose`, so MuJoCo 3 welds each gripper 13.5 cm away from its mocap body
(fixed in `sim.align_welds`), and the weld's soft solimp lets the gripper lag its target by centimetres (a stiff
weld in the mocap env: it is only the planner's tool). The waypoints here are for the *fingertips* (not the
wrist link), and the phases after a grasp aim at where the held object is now (the cube in the right hand for
the handover; the peg and socket in the hands for the insertion), read from the simulation every step.

`plan(kind, seed)` rolls the script out in the env `PLANNER[kind]` names and returns the joint trajectory
`AlohaEnv` replays, one action per step (open loop in the replaying env; planned on the first expert_action()):

  mocap (transfer cube, 30/30): `plan_mocap`, ACT's recipe: the mocap env's joint positions, gripper entries
        overwritten by the commanded opening (ACT's `record_sim_episodes.py`).
  joint (insertion, 30/30; the mocap plan replayed 5/30): `plan_joint`, the same waypoints rolled out in a second
        joint env: IK of each waypoint's gripper pose, plus an integral term on the joint error that servos out
        the position servos' sag, and the final approach aimed every step at the measured peg and socket poses.
        The actions it sent are the trajectory, so the replay is the planned rollout itself (bit-identical).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from dm_control.rl.control import PhysicsError

from resvla.envs.aloha import sim

TIP = 0.14  # fingertip point along the gripper link's x axis (finger meshes span x 0.064–0.154 m, measured)
PLAN_STEPS = 300  # the script's length (the env's default step cap); both tasks succeed by ~step 220


def _rot(axis: str, degrees: float) -> np.ndarray:
    c, s = np.cos(np.deg2rad(degrees)), np.sin(np.deg2rad(degrees))
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def _quat(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    return q


# Gripper orientations (the gripper link's world rotation): x is the approach axis, the fingers close along y.
LEFT_HOME, RIGHT_HOME = np.eye(3), _rot("z", 180)
PICK_TILT = 60  # degrees below horizontal, as in ACT's script
LEFT_PICK = LEFT_HOME @ _rot("y", PICK_TILT)
RIGHT_PICK = RIGHT_HOME @ _rot("y", PICK_TILT)
LEFT_HANDOVER = _rot("x", 90)
PEG_TILT, PEG_DX = 60, 0.005  # the right gripper tilted 60° down, fingers closing across the peg's width
# The right fingertips' height above the peg's centre at the grasp, per planner. In the joint env, tips at -7 mm
# (ACT's depth, kept for the mocap planner) press the finger pads onto the table, whose friction holds the
# fingers open (measured: they closed only once lifted clear of the peg, 0/6 seeds); 12–20 mm all grasp (30/30).
PEG_DZ = {"mocap": -0.007, "joint": 0.015}


@dataclass
class Waypoint:
    t: int  # step at which the pose is reached
    tip: object  # fingertip xyz, or a callable(physics) → xyz evaluated on the live state (closed loop)
    R: object  # gripper-link rotation, or a callable(physics) → rotation
    grip: float  # normalized opening: 0 closed, 1 open


class Arm:
    """One arm's waypoints; the segment toward a waypoint starts from the pose commanded when it began."""

    def __init__(self, waypoints: list[Waypoint]):
        self.waypoints = waypoints
        self.index = 0
        self.start = None  # (t, tip, quat, grip) at the current segment's start

    def command(self, t: int, physics, current) -> tuple[np.ndarray, np.ndarray, float]:
        while self.index < len(self.waypoints) - 1 and t >= self.waypoints[self.index].t:
            self.index += 1
            self.start = None
        wp = self.waypoints[self.index]
        if self.start is None:
            self.start = (t, *current)
        t0, tip0, q0, g0 = self.start
        tip1 = np.asarray(wp.tip(physics) if callable(wp.tip) else wp.tip, dtype=np.float64)
        q1 = _quat(wp.R(physics) if callable(wp.R) else wp.R)
        if np.dot(q0, q1) < 0:
            q1 = -q1
        f = 1.0 if wp.t <= t0 else min(1.0, (t + 1 - t0) / (wp.t - t0))
        q = q0 + (q1 - q0) * f
        return tip0 + (tip1 - tip0) * f, q / np.linalg.norm(q), g0 + (wp.grip - g0) * f


def _body_pos(name):
    return lambda physics: physics.named.data.xpos[name].copy()


def _script(kind: str, physics, mode: str = "mocap") -> tuple[list[Waypoint], list[Waypoint]]:
    d = physics.data
    if kind == "transfer_cube":
        cube = d.qpos[16:19].copy()
        cube[2] = 0.02  # resting on the table (sampled 3 cm above it)
        meet = np.array([0.0, 0.5, 0.25])

        def cube_now(dx):
            return lambda ph: ph.named.data.xpos["box"] + [dx, 0, 0]

        right = [
            Waypoint(50, cube + [0.005, 0, 0.06], RIGHT_PICK, 1),
            Waypoint(80, cube + [0.005, 0, -0.012], RIGHT_PICK, 1),  # tips 8 mm above the table
            Waypoint(100, cube + [0.005, 0, -0.012], RIGHT_PICK, 0),
            Waypoint(135, meet + [0.05, 0, 0], RIGHT_PICK, 0),
            Waypoint(150, meet, RIGHT_PICK, 0),
            Waypoint(205, meet, RIGHT_PICK, 0),
            Waypoint(225, meet, RIGHT_PICK, 1),
            Waypoint(255, meet + [0.1, 0, 0], RIGHT_PICK, 1),
            Waypoint(PLAN_STEPS, meet + [0.1, 0, 0], RIGHT_PICK, 1),
        ]
        left = [
            Waypoint(100, meet + [-0.12, 0, 0], LEFT_HANDOVER, 1),
            Waypoint(150, meet + [-0.12, 0, 0], LEFT_HANDOVER, 1),
            Waypoint(185, cube_now(-0.005), LEFT_HANDOVER, 1),  # tips just past the cube's middle
            Waypoint(205, cube_now(-0.005), LEFT_HANDOVER, 0),
            Waypoint(225, cube_now(-0.005), LEFT_HANDOVER, 0),
            Waypoint(255, meet + [-0.12, 0, 0], LEFT_HANDOVER, 0),
            Waypoint(PLAN_STEPS, meet + [-0.12, 0, 0], LEFT_HANDOVER, 0),
        ]
        return left, right
    if kind == "insertion":
        peg, socket = d.qpos[16:19].copy(), d.qpos[23:26].copy()
        rpick = RIGHT_HOME @ _rot("y", PEG_TILT)
        dz = PEG_DZ[mode]
        peg[2], socket[2] = 0.01, 0.02  # resting heights
        meet = np.array([0.0, 0.5, 0.15])

        def peg_to_socket(gap):
            # Right fingertips go where the peg's centre must be for its tip to be `gap` short of the socket
            # mouth, on the socket's axis (both read live: closed loop on how each was grasped).
            def target(ph):
                tips = _tips(ph, "right")
                peg_c, sock_c = ph.named.data.xpos["peg"], ph.named.data.xpos["socket"]
                want = sock_c + [0.06 + 0.06 + gap, 0, 0]
                if peg_c[2] < 0.05:  # the peg is not in the hand: no object to aim, hold still
                    return tips
                return tips + (want - peg_c)
            return target

        left = [
            Waypoint(60, socket + [-0.005, 0, 0.07], LEFT_PICK, 1),
            Waypoint(90, socket + [-0.005, 0, -0.01], LEFT_PICK, 1),
            Waypoint(100, socket + [-0.005, 0, -0.01], LEFT_PICK, 0),
            Waypoint(125, socket + [-0.005, 0, -0.01], LEFT_PICK, 0),  # the fingers close at ~1 mm/step
            Waypoint(165, meet + [-0.1, 0, 0], LEFT_PICK, 0),
            Waypoint(PLAN_STEPS, meet + [-0.1, 0, 0], LEFT_PICK, 0),
        ]
        right = [
            Waypoint(60, peg + [PEG_DX, 0, 0.07], rpick, 1),
            Waypoint(90, peg + [PEG_DX, 0, dz], rpick, 1),
            Waypoint(100, peg + [PEG_DX, 0, dz], rpick, 0),
            Waypoint(125, peg + [PEG_DX, 0, dz], rpick, 0),
            Waypoint(165, meet + [0.15, 0, 0.0], rpick, 0),
            Waypoint(195, peg_to_socket(0.03), rpick, 0),
            Waypoint(245, peg_to_socket(-0.05), rpick, 0),  # 5 cm in: the pin is 4 cm from the mouth
            Waypoint(PLAN_STEPS, peg_to_socket(-0.05), rpick, 0),
        ]
        return left, right
    raise ValueError(kind)


def _tips(physics, side: str) -> np.ndarray:
    body = physics.named.data
    return body.xpos[f"vx300s_{side}/gripper_link"] + body.xmat[f"vx300s_{side}/gripper_link"].reshape(3, 3)[:, 0] * TIP


# The joint env's position servos (kp per arm joint, from the scene's actuators) sag under gravity: the wrist's
# kp is 50/20/10. Adding bias/kp to the recorded target makes the servo hold the planned pose.
ARM_KP = np.array([800.0, 1600.0, 800.0, 10.0, 50.0, 20.0])
GRAVITY_FEEDFORWARD = False  # measured: no gain on insertion (1/12 with, 1/12 without, seeds 0–11)


def _hold_offset(physics) -> np.ndarray:
    """Per action entry: the target offset at which the joint env's servos cancel gravity (and Coriolis) at
    the current state (grippers: 0)."""
    out = np.zeros(14)
    bias = physics.data.qfrc_bias
    out[0:6] = bias[0:6] / ARM_KP
    out[7:13] = bias[8:14] / ARM_KP
    return out


@dataclass
class Plan:
    joints: np.ndarray  # (steps + 1, 14): the joint env's actions, step by step
    planned_success: bool  # reward 4 reached in the planner's rollout (the mocap env, or the joint env itself)
    object_pose: np.ndarray
    planner: str = "mocap"


# Which env each task's expert is planned in (measured, docs/aloha.md): the transfer cube replays its mocap plan
# 30/30; the insertion's mocap plan replays 5/30 (the peg arrives 1–2 cm off the socket's axis), planned in the
# joint env it succeeds 30/30.
PLANNER = {"transfer_cube": "mocap", "insertion": "joint"}


def plan(kind: str, seed: int, env=None, steps: int = PLAN_STEPS, planner: str | None = None, log=None) -> Plan:
    """The expert's joint trajectory for `seed` (`joints[t + 1]` is the action at step t), planned in
    `PLANNER[kind]`'s env (or `planner`'s); `env`, if given, must be that kind of env."""
    planner = planner or PLANNER[kind]
    if planner == "mocap":
        return plan_mocap(kind, seed, env, steps, log)
    if planner == "joint":
        return plan_joint(kind, seed, env, steps, log)
    raise ValueError(planner)


def plan_mocap(kind: str, seed: int, env=None, steps: int = PLAN_STEPS, log=None) -> Plan:
    """Roll the script out in the mocap env for `seed` and return the joint trajectory to replay (ACT's
    recipe: the measured joint positions, gripper entries overwritten by the commanded opening)."""
    env = env if env is not None else sim.make_control_env(kind, "mocap")
    pose = sim.sample_object_pose(kind, seed)
    env.task.object_pose = pose
    ts = env.reset()
    physics = env.physics
    left, right = (Arm(w) for w in _script(kind, physics, "mocap"))
    cmd = {}
    for i, side in enumerate(("left", "right")):
        cmd[side] = (_tips(physics, side), physics.data.mocap_quat[i].copy(), 0.0)
    joints = [ts.observation["qpos"].copy()]
    bias = [_hold_offset(physics)]
    grips = [(0.0, 0.0)]
    success = False
    for t in range(steps):
        action = []
        for side, arm in (("left", left), ("right", right)):
            tip, q, g = arm.command(t, physics, cmd[side])
            cmd[side] = (tip, q, g)
            R = np.zeros(9)
            mujoco.mju_quat2Mat(R, q)
            wrist = tip - R.reshape(3, 3)[:, 0] * TIP
            action.append(np.concatenate([wrist, q, [g]]))
        ts = env.step(np.concatenate(action))
        success |= ts.reward == sim.MAX_REWARD
        if log is not None:
            log(t, physics, ts.reward)
        joints.append(ts.observation["qpos"].copy())
        bias.append(_hold_offset(physics))
        grips.append((cmd["left"][2], cmd["right"][2]))
    joints = np.asarray(joints)
    if GRAVITY_FEEDFORWARD:
        joints += np.asarray(bias)
    joints[:, 6], joints[:, 13] = np.asarray(grips).T  # the commanded openings, as ACT records them
    return Plan(joints=joints, planned_success=bool(success), object_pose=pose, planner="mocap")


# --- the joint-env planner (closed loop in the env that is replayed) ---------------------------------------------
# Why: a trajectory planned in the mocap env and replayed in the joint env puts the peg 1–2 cm above the socket's
# axis (the joint servos, wrist kp 50/20/10, sag under gravity where the stiff weld did not), more than the
# socket's 8 mm clearance: the peg strikes the socket's rim and is knocked out of the hand (docs/aloha.md).
# Planning in a copy of the joint env itself makes the recorded actions the ones that succeeded: MuJoCo is
# deterministic, so replaying them from the same seed reproduces the episode exactly.

ARM_DOFS = {"left": np.arange(0, 6), "right": np.arange(8, 14)}
ACTION_ARM = {"left": np.arange(0, 6), "right": np.arange(7, 13)}
KI = 0.3  # per-step integral gain on the joint error (target − measured): removes the servos' sag
I_MAX = 0.3  # rad, anti-windup


class IK:
    """Damped least-squares inverse kinematics of one arm's gripper link, on a scratch copy of the model."""

    def __init__(self, model):
        self.m, self.d = model, mujoco.MjData(model)
        self.body = {s: model.body(f"vx300s_{s}/gripper_link").id for s in ARM_DOFS}
        self.jacp, self.jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))

    def solve(self, side, qpos, pos, R, iters=30, damping=1e-3):
        m, d, dofs, b = self.m, self.d, ARM_DOFS[side], self.body[side]
        d.qpos[:] = qpos
        lo, hi = m.jnt_range[dofs, 0], m.jnt_range[dofs, 1]
        for _ in range(iters):
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            Rc = d.xmat[b].reshape(3, 3)
            err = np.concatenate([pos - d.xpos[b], 0.5 * sum(np.cross(Rc[:, i], R[:, i]) for i in range(3))])
            if np.linalg.norm(err[:3]) < 1e-5 and np.linalg.norm(err[3:]) < 1e-4:
                break
            mujoco.mj_jacBody(m, d, self.jacp, self.jacr, b)
            J = np.vstack([self.jacp[:, dofs], self.jacr[:, dofs]])
            dq = J.T @ np.linalg.solve(J @ J.T + damping * np.eye(6), err)
            d.qpos[dofs] = np.clip(d.qpos[dofs] + dq, lo, hi)
        return d.qpos[dofs].copy()


def plan_joint(kind: str, seed: int, env=None, steps: int = PLAN_STEPS, log=None) -> Plan:
    """Roll the script out in a joint env (the env the plan is replayed in), each step solving IK for the
    waypoint's gripper pose and servoing out the tracking error; return the actions it sent."""
    env = env if env is not None else sim.make_control_env(kind, "joint")
    pose = sim.sample_object_pose(kind, seed)
    env.task.object_pose = pose
    ts = env.reset()
    physics = env.physics
    ik = IK(physics.model.ptr)
    left, right = (Arm(w) for w in _script(kind, physics, "joint"))
    cmd = {side: (_tips(physics, side), _quat(physics.named.data.xmat[f"vx300s_{side}/gripper_link"].reshape(3, 3)),
                  0.0) for side in ARM_DOFS}
    q_ik = physics.data.qpos.copy()
    integral = np.zeros(14)
    joints = [ts.observation["qpos"].copy()]
    success = False
    for t in range(steps):
        action = np.zeros(14)
        for side, arm in (("left", left), ("right", right)):
            tip, q, g = arm.command(t, physics, cmd[side])
            cmd[side] = (tip, q, g)
            R = np.zeros(9)
            mujoco.mju_quat2Mat(R, q)
            R = R.reshape(3, 3)
            q_ik[ARM_DOFS[side]] = ik.solve(side, q_ik, tip - R[:, 0] * TIP, R)
            a = ACTION_ARM[side]
            err = q_ik[ARM_DOFS[side]] - physics.data.qpos[ARM_DOFS[side]]
            integral[a] = np.clip(integral[a] + KI * err, -I_MAX, I_MAX)
            action[a] = q_ik[ARM_DOFS[side]] + integral[a]
            action[a[-1] + 1] = g
        action = action.astype(np.float32).astype(np.float64)  # as replayed (float32 actions): bit-identical
        try:
            ts = env.step(action)
        except PhysicsError:  # a diverged simulation: the plan fails (the replay would diverge too)
            break
        success |= ts.reward == sim.MAX_REWARD
        joints.append(action)
        if log is not None:
            log(t, physics, ts.reward)
        if ts.reward == sim.MAX_REWARD:
            break
    return Plan(joints=np.asarray(joints), planned_success=bool(success), object_pose=pose, planner="joint")
