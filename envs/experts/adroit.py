"""Heuristic expert controllers for the Adroit hand tasks (gymnasium-robotics ``AdroitHand*-v1``).

Each controller is a small phase machine that reads privileged simulator state (object, handle, nail and
target poses from ``gym_env.unwrapped.data``) and returns the env's normalised action: joint position
targets in [-1, 1], mapped by the env onto each actuator's ctrlrange.

The arm actuators are stiff affine servos (force = g*ctrl + b1*q) that sag under gravity, so joint
targets are turned into controls with gravity compensation (``qfrc_bias``); palm motions come from damped
least-squares steps on the palm site's Jacobian (``mujoco.mj_jacSite``).

Controllers keep a phase; they detect a new episode themselves (simulator time went backwards) and also
expose ``reset()``, which a caller may use at episode reset.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import mujoco
import numpy as np

TASKS = ("door", "hammer", "relocate", "pen")

# Finger joints of the Shadow hand, in actuator order after the arm/wrist.
_FINGERS = ("FF", "MF", "RF", "LF")


class _Rig:
    """Named access to an Adroit model/data pair and the env's action normalisation."""

    def __init__(self, gym_env) -> None:
        u = gym_env.unwrapped
        if not hasattr(u, "model") or not hasattr(u, "data"):
            raise TypeError(
                "make_adroit_expert needs a MuJoCo gymnasium env (env.unwrapped.model/.data); "
                f"got {type(u).__name__}. Pass the env from gymnasium.make('AdroitHand<Task>-v1')."
            )
        self.env = u
        self.m: mujoco.MjModel = u.model
        self.d: mujoco.MjData = u.data
        m = self.m
        lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
        self.mean, self.rng = 0.5 * (lo + hi), 0.5 * (hi - lo)
        jnt = m.actuator_trnid[:, 0]
        self.act_qadr = m.jnt_qposadr[jnt]
        self.act_dadr = m.jnt_dofadr[jnt]
        self.act_names = [m.actuator(i).name[2:] for i in range(m.nu)]  # strip the "A_" prefix
        self.idx = {n: i for i, n in enumerate(self.act_names)}
        self.jac = np.zeros((3, m.nv))
        self.jacr = np.zeros((3, m.nv))

    # --- state -------------------------------------------------------------------------------
    def site(self, name: str) -> np.ndarray:
        return self.d.site(name).xpos.copy()

    def body(self, name: str) -> np.ndarray:
        return self.d.body(name).xpos.copy()

    def joint_q(self, name: str) -> float:
        return float(self.d.joint(name).qpos[0])

    def q_act(self) -> np.ndarray:
        """Current positions of every actuated joint, in actuator order."""
        return self.d.qpos[self.act_qadr].copy()

    # --- commands ----------------------------------------------------------------------------
    def action(self, q_cmd: np.ndarray) -> np.ndarray:
        """Normalised action whose servos hold ``q_cmd`` (actuator order) against gravity."""
        m, d = self.m, self.d
        g, b0, b1 = m.actuator_gainprm[:, 0], m.actuator_biasprm[:, 0], m.actuator_biasprm[:, 1]
        ctrl = (d.qfrc_bias[self.act_dadr] - b0 - b1 * q_cmd) / g
        return np.clip((ctrl - self.mean) / self.rng, -1.0, 1.0).astype(np.float32)

    def ik_step(
        self,
        site: str,
        target: np.ndarray,
        joints: Sequence[str],
        rot: np.ndarray | None = None,
        max_step: float = 0.05,
        rot_weight: float = 0.3,
        damping: float = 1e-4,
    ) -> np.ndarray:
        """Joint step (for ``joints``) taking ``site`` towards ``target`` (and frame ``rot``), by DLS.

        Joints at a range limit that the step would push further are dropped and the step re-solved.
        """
        sid = self.m.site(site).id
        mujoco.mj_jacSite(self.m, self.d, self.jac, self.jacr, sid)
        acts = [self.idx[j] for j in joints]
        cols = self.act_dadr[acts]
        err = np.asarray(target, dtype=float) - self.d.site_xpos[sid]
        n = np.linalg.norm(err)
        if n > max_step:
            err = err * (max_step / n)
        jac = self.jac[:, cols]
        if rot is not None:
            cur = self.d.site_xmat[sid].reshape(3, 3)
            werr = 0.5 * sum(np.cross(cur[:, i], rot[:, i]) for i in range(3))
            err = np.concatenate([err, rot_weight * werr])
            jac = np.vstack([jac, rot_weight * self.jacr[:, cols]])
        q = self.d.qpos[self.act_qadr[acts]]
        lo, hi = self.m.jnt_range[self.m.actuator_trnid[acts, 0]].T
        free = np.ones(len(acts), dtype=bool)
        dq = np.zeros(len(acts))
        for _ in range(3):
            js = jac[:, free]
            dq[:] = 0.0
            dq[free] = js.T @ np.linalg.solve(js @ js.T + damping * np.eye(len(err)), err)
            stuck = free & (((q <= lo + 0.015) & (dq < 0)) | ((q >= hi - 0.015) & (dq > 0)))
            if not stuck.any():
                break
            free &= ~stuck
        return dq

    def arm_targets(self, joints: Sequence[str], dq: np.ndarray, gain: float = 3.0,
                    kd: float = 0.05) -> np.ndarray:
        """Joint targets (all actuators, current positions elsewhere) stepping ``joints`` by ``gain*dq``,
        with velocity feedback ``kd`` on the arm slides (``ART*``), whose servos are under-damped;
        the lighter rotary joints would go unstable under the one-step delay."""
        q_cmd = self.q_act()
        acts = [self.idx[j] for j in joints]
        heavy = np.array([j.startswith("ART") for j in joints])
        q_cmd[acts] += gain * dq - kd * heavy * self.d.qvel[self.act_dadr[acts]]
        return q_cmd

    def site_rot(self, site: str) -> np.ndarray:
        return self.d.site(site).xmat.reshape(3, 3).copy()

    def with_joints(self, q: np.ndarray, values: dict[str, float]) -> np.ndarray:
        q = q.copy()
        for name, v in values.items():
            q[self.idx[name]] = v
        return q


def _finger_posture(rig: _Rig, q: np.ndarray, flex: float, thumb: dict[str, float] | None = None,
                    fingers: Sequence[str] = _FINGERS, spread: float = 0.0) -> np.ndarray:
    """Set MCP/PIP/DIP flexion of ``fingers`` to ``flex`` (radians) and optional thumb joints."""
    vals: dict[str, float] = {}
    for f in fingers:
        vals[f"{f}J3"] = spread
        for k in ("2", "1", "0"):
            vals[f"{f}J{k}"] = flex
    vals.update(thumb or {})
    return rig.with_joints(q, vals)


class _Expert:
    """Base phase machine: detects episode resets from simulator time and maps state to an action."""

    def __init__(self, gym_env) -> None:
        self.rig = _Rig(gym_env)
        self._t_last = np.inf
        self.reset()

    def reset(self) -> None:
        """Start a new episode (also done automatically when simulator time goes backwards)."""
        self.phase = 0
        self.t_phase = 0
        self.memo: dict[str, np.ndarray] = {}

    def goto(self, phase: int) -> None:
        self.phase, self.t_phase = phase, 0

    def __call__(self, obs: np.ndarray | None = None) -> np.ndarray:
        t = float(self.rig.d.time)
        if t < self._t_last:
            self.reset()
        self._t_last = t
        q = self.control()
        self.t_phase += 1
        return self.rig.action(q)

    def control(self) -> np.ndarray:  # pragma: no cover - overridden
        raise NotImplementedError


def _rot_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix for ``angle`` about unit ``axis`` (Rodrigues)."""
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, np.asarray(axis, dtype=float), float(angle))
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


class DoorExpert(_Expert):
    """Open the door: grab the lever, roll the arm to turn the latch, pull the door along its arc,
    then let go, reach round the free edge and push the door's back face until it is fully open."""

    ARM = ("ARTz", "ARRx", "ARRy", "ARRz", "WRJ1", "WRJ0")
    GRIP = np.array([0.0, -0.01, 0.0])  # palm site relative to the handle site when gripping
    LATCH_GOAL = 1.55  # latch angle to turn to (the bolt clears the frame above ~1.3 rad)
    LATCH_PULL = 1.3
    STEP = 0.08  # max palm-site step per control step (m)
    PULL_STEP = 0.1
    SWING = 0.3  # lead angle (rad) of the pull target about the hinge
    RELEASE = 0.4  # door angle at which the hand lets go: the door's momentum swings it fully open
    GAIN, KD = 3.0, 0.0  # joint-step gain and slide velocity feedback (see _Rig.arm_targets)
    CLEAR = (-0.40, -0.32, -0.12)  # where the open hand waits, in the door's hinge frame (in front of it)

    def _door_point(self, a: float, b: float, z: float) -> np.ndarray:
        """World point at (a, b, z) in the door's hinge frame (x along the closed door, y its normal)."""
        r = self.rig
        hinge_p = r.d.xanchor[r.m.joint("door_hinge").id]
        phi = r.joint_q("door_hinge")
        c, s = np.cos(phi), np.sin(phi)
        return hinge_p + np.array([c * a - s * b, s * a + c * b, z])

    def control(self) -> np.ndarray:
        r = self.rig
        handle = r.site("S_handle")
        grasp = r.site("S_grasp")
        rot = self.memo.setdefault("rot0", r.site_rot("S_grasp"))
        flex, step = 0.2, self.STEP
        if self.phase == 0:  # above the lever
            target = handle + self.GRIP + np.array([0.0, 0.0, 0.06])
            if np.linalg.norm(target - grasp) < 0.02 or self.t_phase > 50:
                self.goto(1)
        elif self.phase == 1:  # descend onto it
            target = handle + self.GRIP
            if self.t_phase > 8:
                self.goto(2)
        elif self.phase == 2:  # close the hand, then remember the grip in the latch frame
            target = handle + self.GRIP
            flex = min(1.4, 0.2 + 0.1 * self.t_phase)
            if self.t_phase > 12:
                lb = r.d.body("latch")
                rl = lb.xmat.reshape(3, 3)
                self.memo["p_l"] = rl.T @ (grasp - lb.xpos)
                self.memo["r_l"] = rl.T @ r.site_rot("S_grasp")
                self.goto(3)
        elif self.phase in (3, 4):  # turn the latch, then swing the grip about the door hinge
            flex = 1.4
            latch = r.joint_q("latch")
            lb = r.d.body("latch")
            rd = lb.xmat.reshape(3, 3) @ _rot_axis(np.array([0.0, 1.0, 0.0]),
                                                   min(self.LATCH_GOAL, latch + 0.4) - latch)
            target = lb.xpos + rd @ self.memo["p_l"]
            rot = rd @ self.memo["r_l"]
            if self.phase == 3 and latch > self.LATCH_PULL:
                self.goto(4)
            if self.phase == 4:
                hinge_p = r.d.xanchor[r.m.joint("door_hinge").id]
                target = hinge_p + _rot_axis(np.array([0.0, 0.0, 1.0]), self.SWING) @ (target - hinge_p)
                step = self.PULL_STEP
                if r.joint_q("door_hinge") > self.RELEASE:
                    self.goto(5)
        if self.phase == 5:  # let go and wait out of the door's way
            flex, rot, target = 0.0, None, self._door_point(*self.CLEAR)
        dq = r.ik_step("S_grasp", target, self.ARM, rot=rot, max_step=step)
        q_cmd = r.arm_targets(self.ARM, dq, gain=self.GAIN, kd=self.KD)
        return _finger_posture(r, q_cmd, flex)

    def debug(self) -> str:
        r = self.rig
        return (f"grasp {r.site('S_grasp').round(3)} handle {r.site('S_handle').round(3)} "
                f"latch {r.joint_q('latch'):.2f} hinge {r.joint_q('door_hinge'):.2f} q {r.q_act()[:6].round(2)}")

    def summary(self) -> str:
        return f"{self.rig.joint_q('door_hinge'):.2f}/{self.phase}"


class RelocateExpert(_Expert):
    """Relocate the ball: palm over it, descend, wrap fingers and thumb round it, carry it to the target."""

    ARM = ("ARTx", "ARTy", "ARTz", "ARRx", "ARRy", "ARRz", "WRJ1", "WRJ0")
    ABOVE = 0.07  # approach height above the ball (m)
    GRIP = np.array([0.0, -0.02, 0.01])  # palm site relative to the ball centre when grasping
    STEP, CARRY_STEP = 0.1, 0.04
    FLEX = (1.0, 1.3, 1.3)  # MCP, PIP, DIP flexion of the closed fingers
    THUMB = {"THJ4": 0.0, "THJ3": 1.3, "THJ2": 0.26, "THJ1": -0.26, "THJ0": -1.5}
    LIFT = 0.08
    LOST = 0.07  # ball this far from its grip point: grasp again
    GAIN, KD = 6.0, 0.4

    def control(self) -> np.ndarray:
        r = self.rig
        ball, goal, grasp = r.body("Object"), r.site("target"), r.site("S_grasp")
        rot = self.memo.setdefault("rot0", r.site_rot("S_grasp"))
        closed, step = 0.0, self.STEP
        if self.phase == 0:  # above the ball
            target = ball + self.GRIP + np.array([0.0, 0.0, self.ABOVE])
            if np.linalg.norm(target - grasp) < 0.02 or self.t_phase > 50:
                self.goto(1)
        elif self.phase == 1:  # descend
            target = ball + self.GRIP
            if np.linalg.norm(target - grasp) < 0.015 or self.t_phase > 20:
                self.goto(2)
        elif self.phase == 2:  # close
            target = ball + self.GRIP
            closed = min(1.0, self.t_phase / 10)
            if self.t_phase > 12:
                self.goto(3)
        else:  # lift, then carry: move the palm so that the ball goes to the target
            closed, step = 1.0, self.CARRY_STEP
            if self.phase == 3:
                target = ball + self.GRIP + np.array([0.0, 0.0, self.LIFT])
                if ball[2] > 0.035 + 0.5 * self.LIFT or self.t_phase > 25:
                    self.goto(4)
            else:
                target = grasp + (goal - ball)
            if np.linalg.norm(ball + self.GRIP - grasp) > self.LOST:
                self.goto(0)
        dq = r.ik_step("S_grasp", target, self.ARM, rot=rot, max_step=step)
        q_cmd = r.arm_targets(self.ARM, dq, gain=self.GAIN, kd=self.KD)
        fingers = {f"{f}J{k}": closed * v for f in _FINGERS for k, v in zip("210", self.FLEX)}
        fingers.update({k: closed * v for k, v in self.THUMB.items()})
        return r.with_joints(q_cmd, fingers)

    def debug(self) -> str:
        r = self.rig
        return (f"grasp {r.site('S_grasp').round(3)} ball {r.body('Object').round(3)} goal {r.site('target').round(3)} "
                f"q {r.q_act()[:8].round(2)}")

    def summary(self) -> str:
        r = self.rig
        return f"{np.linalg.norm(r.body('Object') - r.site('target')):.2f}/{self.phase}"
