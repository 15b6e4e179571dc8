"""Heuristic expert controllers for the Adroit hand tasks (gymnasium-robotics ``AdroitHand*-v1``).

``make_adroit_expert(task, gym_env)`` returns a callable ``policy(obs) -> action`` (float32 in [-1, 1],
the env's normalised actuator targets). The controllers read privileged simulator state from
``gym_env.unwrapped.model/data`` (handle, latch and hinge; ball and target; hammer, nail and board) and
run a small phase machine: reach, grasp, act on the object, hold. Door, hammer and relocate are scripted;
pen (in-hand reorientation) is a sampling-based predictive controller that plans on a copy of the
simulator state.

Arm actuators are stiff affine servos (force = g*ctrl + b1*q) that sag under gravity: joint targets are
turned into controls with gravity compensation (``qfrc_bias``). Palm (or held-tool) motions are damped
least-squares steps on ``mujoco.mj_jacSite`` / ``mj_jac``. A controller keeps its phase between calls and
starts over by itself when simulator time goes backwards (an env reset); ``policy.reset()`` does it
explicitly. Given the simulator state the controllers are deterministic.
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
        self.palm_id = m.body("palm").id
        self.jac = np.zeros((3, m.nv))
        self.jacr = np.zeros((3, m.nv))

    # --- state -------------------------------------------------------------------------------
    def site(self, name: str) -> np.ndarray:
        return self.d.site(name).xpos.copy()

    def body(self, name: str) -> np.ndarray:
        return self.d.body(name).xpos.copy()

    def body_point(self, body: int | str, offset: np.ndarray) -> np.ndarray:
        """World position of ``offset`` given in ``body``'s frame."""
        b = self.d.body(body)
        return b.xpos + b.xmat.reshape(3, 3) @ np.asarray(offset, dtype=float)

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
        target: np.ndarray,
        joints: Sequence[str],
        site: str = "S_grasp",
        point: np.ndarray | None = None,
        rot: np.ndarray | None = None,
        max_step: float = 0.05,
        rot_weight: float = 0.3,
        damping: float = 1e-4,
    ) -> np.ndarray:
        """Joint step (for ``joints``) taking a hand ``site`` towards ``target`` (and its frame towards
        ``rot``) by damped least squares. ``point``: move this world point instead, as if it were fixed
        to the palm (a held tool). Joints at a range limit that the step would push further are dropped
        and the step re-solved."""
        if point is None:
            sid = self.m.site(site).id
            point = self.d.site_xpos[sid]
            mujoco.mj_jacSite(self.m, self.d, self.jac, self.jacr, sid)
        else:
            mujoco.mj_jac(self.m, self.d, self.jac, self.jacr, point, self.palm_id)
        acts = [self.idx[j] for j in joints]
        cols = self.act_dadr[acts]
        err = np.asarray(target, dtype=float) - point
        n = np.linalg.norm(err)
        if n > max_step:
            err = err * (max_step / n)
        jac = self.jac[:, cols]
        if rot is not None:
            cur = self.d.site(site).xmat.reshape(3, 3)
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


def _hand(rig: _Rig, q: np.ndarray, flex: Sequence[float], thumb: dict[str, float] | None = None,
          closed: float = 1.0) -> np.ndarray:
    """Set the four fingers' MCP/PIP/DIP flexion to ``closed * flex`` (no spread) and the thumb joints to
    ``closed * thumb``."""
    vals = {f"{f}J{k}": closed * v for f in _FINGERS for k, v in zip("3210", (0.0, *flex), strict=True)}
    vals.update({k: closed * v for k, v in (thumb or {}).items()})
    return rig.with_joints(q, vals)


def _rot_axis(axis: Sequence[float], angle: float) -> np.ndarray:
    """Rotation matrix for ``angle`` (rad) about the unit ``axis``."""
    quat, mat = np.zeros(4), np.zeros(9)
    mujoco.mju_axisAngle2Quat(quat, np.asarray(axis, dtype=float), float(angle))
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


class _Expert:
    """Phase machine base: detects episode resets from simulator time and turns joint targets into actions."""

    NEEDS: tuple[str, ...] = ()  # sites, bodies or joints of the task's model that the controller reads

    def __init__(self, gym_env) -> None:
        self.rig = _Rig(gym_env)
        m = self.rig.m
        names = {m.site(i).name for i in range(m.nsite)} | {m.body(i).name for i in range(m.nbody)}
        names |= {m.joint(i).name for i in range(m.njnt)} | set(self.rig.idx)
        missing = [n for n in self.NEEDS if n not in names]
        if missing:
            raise ValueError(f"{type(self).__name__} needs {missing} in the env's model, which lacks them; "
                             "pass the gymnasium env of the matching AdroitHand<Task>-v1 task")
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
        """Action for the env's current state (``obs`` is not needed: the state is read from the sim)."""
        t = float(self.rig.d.time)
        if t < self._t_last:
            self.reset()
        self._t_last = t
        action = self.act()
        self.t_phase += 1
        return action

    def act(self) -> np.ndarray:
        """Normalised action for the current state (default: servo the joint targets of ``control``)."""
        return self.rig.action(self.control())

    def control(self) -> np.ndarray:
        """Joint targets for every actuator (actuator order); advances the phase."""
        raise NotImplementedError(f"{type(self).__name__} must implement control() or act()")


class DoorExpert(_Expert):
    """Open the door: grab the lever, roll the arm to turn the latch past the frame, pull the door along
    its arc, then let go early: the door's momentum swings it fully open while the hand waits clear."""

    ARM = ("ARTz", "ARRx", "ARRy", "ARRz", "WRJ1", "WRJ0")
    NEEDS = (*ARM, "S_grasp", "S_handle", "latch", "door_hinge")
    GRIP = np.array([0.0, -0.01, 0.0])  # palm site relative to the handle site when gripping
    ABOVE = 0.06
    LATCH_GOAL, LATCH_PULL = 1.55, 1.3  # the latch bolt clears the frame above ~1.3 rad
    STEP, PULL_STEP = 0.08, 0.1  # max palm-site step per control step (m)
    SWING = 0.3  # lead angle (rad) of the pull target about the hinge
    RELEASE = 0.4  # door angle (rad) at which the hand lets go
    CLEAR = (-0.40, -0.32, -0.12)  # where the open hand waits, in the door's hinge frame (in front of it)
    GAIN = 3.0
    FLEX_OPEN, FLEX_SHUT = 0.2, 1.4

    def _door_point(self, a: float, b: float, z: float) -> np.ndarray:
        """World point at (a, b, z) in the door's hinge frame (x along the closed door, y its normal)."""
        r = self.rig
        hinge = r.d.xanchor[r.m.joint("door_hinge").id]
        phi = r.joint_q("door_hinge")
        c, s = np.cos(phi), np.sin(phi)
        return hinge + np.array([c * a - s * b, s * a + c * b, z])

    def control(self) -> np.ndarray:
        r = self.rig
        handle, grasp = r.site("S_handle"), r.site("S_grasp")
        rot = self.memo.setdefault("rot0", r.site_rot("S_grasp"))
        flex, step = self.FLEX_OPEN, self.STEP
        if self.phase == 0:  # above the lever
            target = handle + self.GRIP + np.array([0.0, 0.0, self.ABOVE])
            if np.linalg.norm(target - grasp) < 0.02 or self.t_phase > 50:
                self.goto(1)
        elif self.phase == 1:  # onto it
            target = handle + self.GRIP
            if self.t_phase > 8:
                self.goto(2)
        elif self.phase == 2:  # close the hand, then remember the grip in the latch frame
            target = handle + self.GRIP
            flex = min(self.FLEX_SHUT, self.FLEX_OPEN + 0.1 * self.t_phase)
            if self.t_phase > 12:
                lb = r.d.body("latch")
                rl = lb.xmat.reshape(3, 3)
                self.memo["p_l"] = rl.T @ (grasp - lb.xpos)
                self.memo["r_l"] = rl.T @ r.site_rot("S_grasp")
                self.goto(3)
        elif self.phase in (3, 4):  # turn the latch (3), then also swing the grip about the hinge (4)
            flex = self.FLEX_SHUT
            latch = r.joint_q("latch")
            lb = r.d.body("latch")
            turn = _rot_axis((0.0, 1.0, 0.0), min(self.LATCH_GOAL, latch + 0.4) - latch)
            rd = lb.xmat.reshape(3, 3) @ turn
            target, rot = lb.xpos + rd @ self.memo["p_l"], rd @ self.memo["r_l"]
            if self.phase == 3 and latch > self.LATCH_PULL:
                self.goto(4)
            elif self.phase == 4:
                hinge = r.d.xanchor[r.m.joint("door_hinge").id]
                target = hinge + _rot_axis((0.0, 0.0, 1.0), self.SWING) @ (target - hinge)
                step = self.PULL_STEP
                if r.joint_q("door_hinge") > self.RELEASE:
                    self.goto(5)
        if self.phase == 5:  # let go and wait out of the door's way
            flex, rot, target = 0.0, None, self._door_point(*self.CLEAR)
        dq = r.ik_step(target, self.ARM, rot=rot, max_step=step)
        return _hand(r, r.arm_targets(self.ARM, dq, gain=self.GAIN, kd=0.0), (flex,) * 3)


class _Grasper(_Expert):
    """Shared opening: palm over an object, descend, close a power grasp (fingers round, thumb under)."""

    ARM: tuple[str, ...] = ()
    OBJECT = "Object"
    ABOVE = 0.07  # approach height above the grasp pose (m)
    GRIP = np.zeros(3)  # palm site relative to the object's body origin when grasping
    STEP = 0.1
    FLEX = (1.2, 1.2, 1.2)  # MCP, PIP, DIP flexion of the closed fingers
    THUMB = {"THJ4": 0.0, "THJ3": 1.3, "THJ2": 0.26, "THJ1": -0.26, "THJ0": -1.5}
    GAIN, KD = 6.0, 0.4
    GRASPED = 3  # first phase after the grasp

    def grasp_phase(self) -> tuple[np.ndarray, float]:
        """Palm target and hand closure for phases 0-2; moves on to ``GRASPED`` when closed."""
        r = self.rig
        pose = r.body(self.OBJECT) + self.GRIP
        grasp = r.site("S_grasp")
        if self.phase == 0:
            target = pose + np.array([0.0, 0.0, self.ABOVE])
            if np.linalg.norm(target - grasp) < 0.02 or self.t_phase > 50:
                self.goto(1)
            return target, 0.0
        if self.phase == 1:
            if np.linalg.norm(pose - grasp) < 0.015 or self.t_phase > 20:
                self.goto(2)
            return pose, 0.0
        closed = min(1.0, self.t_phase / 10)
        if self.t_phase > 12:
            self.goto(self.GRASPED)
        return pose, closed

    def command(self, target: np.ndarray, closed: float, step: float, rot: np.ndarray | None = None,
                point: np.ndarray | None = None) -> np.ndarray:
        r = self.rig
        dq = r.ik_step(target, self.ARM, point=point, rot=rot, max_step=step)
        return _hand(r, r.arm_targets(self.ARM, dq, gain=self.GAIN, kd=self.KD), self.FLEX, self.THUMB, closed)


class RelocateExpert(_Grasper):
    """Relocate the ball: grasp it from above, lift, and move the palm until the ball sits on the target."""

    ARM = ("ARTx", "ARTy", "ARTz", "ARRx", "ARRy", "ARRz", "WRJ1", "WRJ0")
    NEEDS = (*ARM, "S_grasp", "Object", "target")
    GRIP = np.array([0.0, -0.02, 0.01])  # the ball sits under the finger roots, in front of the thumb
    CARRY_STEP = 0.04  # slow enough for the weak finger servos to keep the ball
    LIFT = 0.08
    LOST = 0.07  # ball this far from its grip point: grasp again

    def control(self) -> np.ndarray:
        r = self.rig
        ball, grasp = r.body("Object"), r.site("S_grasp")
        rot = self.memo.setdefault("rot0", r.site_rot("S_grasp"))
        if self.phase < self.GRASPED:
            target, closed = self.grasp_phase()
            return self.command(target, closed, self.STEP, rot=rot)
        if self.phase == 3:  # lift
            target = ball + self.GRIP + np.array([0.0, 0.0, self.LIFT])
            if ball[2] > 0.035 + 0.5 * self.LIFT or self.t_phase > 25:
                self.goto(4)
        else:  # carry: move the palm by the ball's offset from the target
            target = grasp + (r.site("target") - ball)
        if np.linalg.norm(ball + self.GRIP - grasp) > self.LOST:
            self.goto(0)
        return self.command(target, 1.0, self.CARRY_STEP, rot=rot)


class HammerExpert(_Grasper):
    """Hammer the nail in: grasp the handle, lift, yaw the hammer face towards the nail, then wind up and
    strike along the nail's axis until it is flush with the board."""

    ARM = ("ARRx", "ARRy", "WRJ1", "WRJ0")
    NEEDS = (*ARM, "S_grasp", "Object", "S_target", "nail_goal")
    GRIP = np.array([0.0, -0.05, 0.015])  # the handle sits under the finger roots
    FLEX = (0.9, 1.5, 1.5)
    GAIN, KD = 4.0, 0.0
    STEP, STRIKE_STEP = 0.08, 0.1
    LIFT = 0.1
    YAW = -0.5  # wrist yaw (WRJ1) from the lift on: turns the hammer face towards the nail
    BACK, DRIVE = 0.06, 0.05  # wind-up distance in front of the nail head, and aim point past it
    FACE = np.array([-0.24, 0.0, -0.04])  # centre of the hammer head's striking face, in the hammer frame
    DONE = 0.005  # nail-to-goal distance (m) at which the hand stops striking (success is < 0.01)

    def control(self) -> np.ndarray:
        r = self.rig
        if self.phase < self.GRASPED:
            target, closed = self.grasp_phase()
            return self.command(target, closed, self.STEP)
        head, goal = r.site("S_target"), r.site("nail_goal")
        out = (head - goal) / max(np.linalg.norm(head - goal), 1e-6)  # nail axis, out of the board
        face = r.body_point("Object", self.FACE)
        if self.phase == 3:  # lift and turn the face towards the nail
            target = self.memo.setdefault("lift", r.site("S_grasp") + np.array([0.0, 0.0, self.LIFT]))
            q_cmd = self.command(target, 1.0, self.STEP)
            q_cmd[r.idx["WRJ1"]] = self.YAW * min(1.0, self.t_phase / 15)
            if self.t_phase > 20:
                self.goto(4)
            return q_cmd
        step = self.STEP
        if self.phase == 4:  # wind up in front of the nail head (and stay there once the nail is in)
            target = head + self.BACK * out
            if np.linalg.norm(head - goal) > self.DONE and (
                    np.linalg.norm(target - face) < 0.02 or self.t_phase > 30):
                self.goto(5)
        else:  # strike through the nail head
            target, step = head - self.DRIVE * out, self.STRIKE_STEP
            if self.t_phase > 12:
                self.goto(4)
        q_cmd = self.command(target, 1.0, step, point=face)
        q_cmd[r.idx["WRJ1"]] = self.YAW
        return q_cmd


class PenExpert(_Expert):
    """Pen reorientation by sampling-based predictive control with the simulator as the model.

    The env judges success at its final step only (pen axis within ~18 degrees of the target's, pen
    within 7.5 cm of the goal ball). The pen rests stably on the open palm, while receding-horizon
    control from the first step (short horizons, cost on alignment and drift) tended to roll it off the
    hand, so the hand holds still until ``WINDOW`` steps before the episode's end, then shoots:
    candidate sequences of one to three held finger/wrist postures are simulated to the final step on a
    scratch ``MjData`` started from the exact current state (``mj_getState``/``mj_setState``, same model,
    so a prediction is what the env will do), and the one whose final state scores best (misalignment,
    drift from the goal ball, pen speed) is executed. A plan is searched in rounds: the first round
    draws postures uniformly, each later one keeps the incumbent and perturbs it with a narrower
    spread (``SIGMAS``), so the search refines what it found instead of restarting. Every ``REPLAN``
    steps the shrunk remainder is planned again the same way with the incumbent kept, so the predicted
    final cost never rises; once the incumbent is predicted to succeed, planning stops. Drift is
    weighted well above misalignment (``W_DIST``): a pen turned into alignment but rolled off the palm
    is a failure, and the weight keeps the search on turns that hold the pen near the ball. The
    episode's length is the gym env's ``spec.max_episode_steps`` (the step counter restarts at every
    reset). Deterministic given the state: the sampler is reseeded at every reset."""

    NEEDS = ("object_top", "object_bottom", "target_top", "target_bottom", "eps_ball", "Object")
    WINDOW, REPLAN = 80, 5  # final steps that are planned; replanning period within them
    FIRST, LATER = 100, 32  # candidates per round at the first plan and at each replan
    ROUNDS_FIRST, ROUNDS_LATER = 4, 2  # search rounds at the first plan and at each replan
    SIGMAS = (0.3, 0.2, 0.1, 0.05)  # spread of the incumbent's perturbations, per round (action units)
    W_DIST = 5.0  # cost per metre of drift beyond 5 cm from the goal ball (misalignment: per unit cos)
    COS, DIST = 0.95, 0.075  # the env's success thresholds

    def __init__(self, gym_env) -> None:
        super().__init__(gym_env)
        m = self.rig.m
        spec = getattr(gym_env, "spec", None)
        self.horizon = int(getattr(spec, "max_episode_steps", None) or 200)
        self.frame_skip = int(getattr(self.rig.env, "frame_skip", 5))
        self.scratch = mujoco.MjData(m)
        self.state_spec = mujoco.mjtState.mjSTATE_INTEGRATION
        self.state = np.zeros(mujoco.mj_stateSize(m, self.state_spec))
        self.sites = [m.site(n).id for n in ("object_top", "object_bottom", "target_top", "target_bottom",
                                             "eps_ball")]
        self.pen = m.body("Object").id

    def reset(self) -> None:
        super().reset()
        self.sampler = np.random.default_rng(0)
        self.plan: np.ndarray | None = None
        self.predicted = (np.inf, False)  # (final cost, success) of the plan, as simulated

    def final_cost(self, d: mujoco.MjData) -> tuple[float, bool]:
        """Cost of a final state (0 when aligned past the margin, near the goal and still) and success."""
        top, bottom, t_top, t_bottom, ball = (d.site_xpos[i] for i in self.sites)
        pen, goal = top - bottom, t_top - t_bottom
        cos = float(pen @ goal / (np.linalg.norm(pen) * np.linalg.norm(goal)))
        dist = float(np.linalg.norm(d.xpos[self.pen] - ball))
        v, w = d.qvel[-6:-3], d.qvel[-3:]
        cost = (max(0.0, self.COS + 0.03 - cos) + self.W_DIST * max(0.0, dist - 0.05)
                + 0.002 * (w @ w) + 0.05 * (v @ v))
        return cost, cos > self.COS and dist < self.DIST

    def simulate(self, seq: np.ndarray) -> tuple[float, bool]:
        """Final cost of executing ``seq`` (normalised actions, one per env step) from the saved state."""
        r, sd = self.rig, self.scratch
        mujoco.mj_setState(r.m, sd, self.state, self.state_spec)
        for a in seq:
            sd.ctrl[:] = r.mean + a * r.rng
            mujoco.mj_step(r.m, sd, nstep=self.frame_skip)
        return self.final_cost(sd)

    def candidates(self, steps: int, n: int, sigma: float) -> list[np.ndarray]:
        """``n`` sequences of ``steps`` actions made of one to three held postures: with an incumbent
        plan, half perturb it (each segment by its own offset of spread ``sigma``); the rest are drawn
        uniformly."""
        rs, nu, out = self.sampler, self.rig.m.nu, []
        for i in range(n):
            cuts = np.sort(rs.integers(1, steps, rs.integers(0, 3))) if steps > 1 else np.zeros(0, int)
            bounds = [0, *cuts, steps]
            if self.plan is not None and i % 2 == 0:
                seq = self.plan[:steps].copy()
                for a, b in zip(bounds[:-1], bounds[1:], strict=True):
                    seq[a:b] += rs.normal(0.0, sigma, nu)
            else:
                seq = np.empty((steps, nu))
                for a, b in zip(bounds[:-1], bounds[1:], strict=True):
                    seq[a:b] = rs.uniform(-1.0, 1.0, nu)
            out.append(np.clip(seq, -1.0, 1.0))
        return out

    def search(self, steps: int, first: bool) -> None:
        """Rounds of sampling from the saved state; the best sequence so far stays the incumbent."""
        rounds, n = (self.ROUNDS_FIRST, self.FIRST) if first else (self.ROUNDS_LATER, self.LATER)
        for k in range(rounds):
            cands = ([] if self.plan is None else [self.plan[:steps]]) + self.candidates(steps, n, self.SIGMAS[k])
            scores = [self.simulate(s) for s in cands]
            best = min(range(len(cands)), key=lambda i: scores[i][0])
            self.plan, self.predicted = cands[best], scores[best]
            if self.predicted[1]:
                return

    def act(self) -> np.ndarray:
        r, left = self.rig, self.horizon - self.t_phase
        if "rest" not in self.memo:  # the posture the episode starts in, which the pen rests on
            self.memo["rest"] = np.clip((r.q_act() - r.mean) / r.rng, -1.0, 1.0)
        if left > self.WINDOW or left < 1:
            return self.memo["rest"].astype(np.float32)
        if self.plan is None or ((self.WINDOW - left) % self.REPLAN == 0 and not self.predicted[1]):
            mujoco.mj_getState(r.m, r.d, self.state, self.state_spec)
            self.search(left, first=self.plan is None)
        action, self.plan = self.plan[0], self.plan[1:]
        return action.astype(np.float32)


_EXPERTS: dict[str, type[_Expert]] = {
    "door": DoorExpert, "hammer": HammerExpert, "relocate": RelocateExpert, "pen": PenExpert,
}


def make_adroit_expert(task: str, gym_env) -> Callable[[np.ndarray], np.ndarray]:
    """Heuristic expert for an Adroit task: ``policy(obs) -> float32 action`` in [-1, 1].

    ``gym_env`` is the gymnasium env (``gymnasium.make("AdroitHand<Task>-v1")`` or one with the same
    physics); the controller reads ``gym_env.unwrapped.model/data`` and ignores ``obs``. It keeps a phase
    and notices a new episode itself (simulator time went backwards); ``policy.reset()`` does it explicitly.
    """
    if task not in _EXPERTS:
        raise ValueError(f"unknown Adroit task {task!r}; expected one of {sorted(_EXPERTS)}")
    return _EXPERTS[task](gym_env)
