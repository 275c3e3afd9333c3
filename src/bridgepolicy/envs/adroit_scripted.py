"""Scripted experts for Adroit's door and hammer.

The door: the hand's edge presses the lever down, the curled fingers hook it, the arm pulls the door along its
arc and lets it swing the rest of the way. The hammer: the hand grasps the handle's far end, lifts the
hammer and swings its head along the nail's line.

Like MetaWorld's scripted policies they read the simulator's state (the latch's and hinge's angles, where the
lever and the hinge are; where the nail and the hammer's head are) and move the hand by feedback on it, so
each action follows from the state the policy will see, smoothly. Their pieces:

  * ``ArmServo`` places a point of the palm (or a point fixed in the palm's frame, such as a held tool) by
    inverse kinematics on the arm's joints (damped least squares on a kinematics-only copy of the model) and
    turns joint targets into actions. The arm's actuators are position servos that apply
    ``500 x ctrl - 200 x q``: the control that holds a joint at ``q*`` against gravity is
    ``(200 q* + bias) / 500``, to which it adds a stiffer and damped feedback on the error (gains ``kp``,
    ``kd``) so that the 5 kg arm follows in a few actions instead of sagging and swinging. The wrist's servos
    (``10 x ctrl - 10 x q``) get the same gravity term.
  * ``ScriptedDoor`` moves a target for the palm along the task's phases, at most ``speed`` metres an
    action:
      1. approach: roll the forearm a quarter turn (palm facing the latch, little finger down), fingers
         curled into a hook, and bring the hand above the lever, ``reach`` from its axis;
      2. press: push the hand's lower edge down along the lever's arc, aiming ``lead`` radians past the
         latch's angle, until the latch is past ``latch_open`` (the door is free from about 1.3 rad);
      3. hook: put the palm against the side of the (now vertical) lever with the fingers behind it;
      4. pull: move the hooked point along the door's arc (its tangent at the lever), ``lead_pull`` metres
         ahead, until the door is past ``release`` radians;
      5. release: open the fingers and back the palm away from the lever; the door swings on (the arm
         cannot reach the lever at 1.35 rad, the success angle).
  * ``ScriptedHammer``: its phases are in its docstring.

Measured over seeded episodes: docs/adroit.md, "Experts made here".
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

DOOR_POSITION_JOINTS = ("ARTz", "ARRx", "ARRy")  # slide forward, pitch, yaw: they place the palm; ARRz rolls it


class ArmServo:
    """Inverse kinematics for a point of the palm, and the actions that hold the arm's joint targets."""

    def __init__(self, env, kp: float, kd: float, free: tuple[str, ...] = DOOR_POSITION_JOINTS,
                 stiffened: tuple[str, ...] = DOOR_POSITION_JOINTS,
                 limits: dict[str, tuple[float, float]] | None = None):
        import mujoco

        m = env.sim.model
        self.model, self.kp, self.kd = m, kp, kd
        self.free, self.stiffened = free, stiffened  # the joints IK moves; those that get kp and kd
        self.names = [m.actuator(i).name.removeprefix("A_") for i in range(m.nu)]
        # each actuator is a position servo: gain x ctrl - stiffness x q (the arm's 500 and 200)
        self.gain = {n: float(m.actuator_gainprm[i, 0]) for i, n in enumerate(self.names)}
        self.stiffness = {n: -float(m.actuator_biasprm[i, 1]) for i, n in enumerate(self.names)}
        joints = {n: m.joint(n).id for n in self.names}
        self.qadr = {n: int(m.jnt_qposadr[j]) for n, j in joints.items()}
        self.dadr = {n: int(m.jnt_dofadr[j]) for n, j in joints.items()}
        self.range = {n: m.jnt_range[j].copy() for n, j in joints.items()}
        self.range.update({n: np.array(r, dtype=np.float64) for n, r in (limits or {}).items()})  # narrower, for IK
        self.palm = m.body("palm").id
        # the palm's largest collision box: its centre is the palm's centre, the point the script places
        boxes = [g for g in range(m.ngeom) if m.geom_bodyid[g] == self.palm and m.geom_contype[g]]
        self.palm_geom = max(boxes, key=lambda g: float(np.prod(m.geom_size[g])))
        self._kin = mujoco.MjData(m)
        self._jac = np.zeros((3, m.nv))

    def palm_centre(self, d) -> np.ndarray:
        return d.geom_xpos[self.palm_geom].copy()

    def palm_point(self, d, offset: np.ndarray) -> np.ndarray:
        """A point fixed in the palm's frame (``offset`` from the palm body's origin), in the world."""
        return d.xpos[self.palm] + d.xmat[self.palm].reshape(3, 3) @ offset

    def offset_of(self, d, point: np.ndarray) -> np.ndarray:
        """The palm-frame offset of a world point, for ``palm_point``."""
        return d.xmat[self.palm].reshape(3, 3).T @ (point - d.xpos[self.palm])

    def solve(self, d, target: np.ndarray, fixed: dict[str, float], offset: np.ndarray | None = None,
              iterations: int = 20, start: dict[str, float] | None = None) -> dict[str, float]:
        """Targets for the ``free`` joints that put the palm's centre (or the ``offset`` point) at ``target``,
        with the ``fixed`` joints at their given values; joints stop at their limits. The search starts from
        the joints' present angles, or from ``start`` where given; ``self.error`` is the distance left."""
        import mujoco

        m, k = self.model, self._kin
        k.qpos[:] = d.qpos
        for n, v in {**(start or {}), **fixed}.items():
            k.qpos[self.qadr[n]] = v
        cols = [self.dadr[n] for n in self.free]
        for _ in range(iterations):
            mujoco.mj_kinematics(m, k)
            mujoco.mj_comPos(m, k)
            x = self.palm_centre(k) if offset is None else self.palm_point(k, offset)
            error = target - x
            if np.linalg.norm(error) < 1e-4:
                break
            mujoco.mj_jac(m, k, self._jac, None, x, self.palm)
            J = self._jac[:, cols]
            step = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(3), error)
            for n, dq in zip(self.free, step):
                k.qpos[self.qadr[n]] = np.clip(k.qpos[self.qadr[n]] + dq, *self.range[n])
        mujoco.mj_kinematics(m, k)
        x = self.palm_centre(k) if offset is None else self.palm_point(k, offset)
        self.error = float(np.linalg.norm(target - x))
        return {**{n: float(k.qpos[self.qadr[n]]) for n in self.free}, **fixed}

    def search(self, d, target: np.ndarray, offset: np.ndarray, per_joint: int = 5) -> dict[str, float]:
        """``solve`` from every point of a grid over the free joints' ranges (``per_joint`` angles each), then
        refined from the best: for targets near the edge of reach, where one start ends at a joint's limit."""
        import itertools

        best, error = None, np.inf
        for angles in itertools.product(*(np.linspace(*self.range[n], per_joint) for n in self.free)):
            solution = self.solve(d, target, {}, offset, iterations=15, start=dict(zip(self.free, angles)))
            if self.error < error:
                best, error = solution, self.error
        return self.solve(d, target, {}, offset, iterations=40, start=best)

    def action(self, env, targets: dict[str, float], fingers: dict[str, float]) -> np.ndarray:
        """The action in [-1, 1] that holds the joints in ``targets`` there against gravity (the stiffened ones
        with the extra feedback) and sends the actuators in ``fingers`` to those angles as they are (every
        actuator named in neither stays at the middle of its range)."""
        sim, d = env.sim, env.sim.data
        ctrl = np.array(sim.act_mean, dtype=np.float64)
        for n, q in targets.items():
            i, dof = self.names.index(n), self.dadr[n]
            push = d.qfrc_bias[dof]
            if n in self.stiffened:
                push += self.kp * (q - d.qpos[self.qadr[n]]) - self.kd * d.qvel[dof]
            ctrl[i] = (self.stiffness[n] * q + push) / self.gain[n]  # gain x ctrl - stiffness x q = push at q
        for n, q in fingers.items():
            ctrl[self.names.index(n)] = q
        return np.clip((ctrl - sim.act_mean) / sim.act_rng, -1.0, 1.0).astype(np.float32)


@dataclass(frozen=True)
class DoorSettings:
    speed: float = 0.03  # m an action, the most the palm's target moves
    roll: float = 1.57  # rad, the forearm's roll: palm towards the latch, little finger down
    roll_rate: float = 0.15  # rad an action while approaching
    curl: tuple[float, float, float] = (1.2, 0.9, 0.5)  # rad, the four fingers' J2, J1, J0: a hook
    reach: float = 0.16  # m from the latch's axis along the lever, where the hand presses
    above: float = 0.05  # m the hand's edge comes down from above the lever
    edge: float = 0.07  # m from the palm's centre down to its lower edge plus the lever's radius
    depth: float = 0.04  # m the target goes below the lever's top while pressing (the push)
    in_front: float = 0.02  # m the palm's centre stays in front of the lever (towards the arm)
    lead: float = 0.7  # rad past the latch's angle the press aims
    latch_open: float = 1.35  # rad: the latch is undone past this
    side: float = 0.031  # m from the lever's axis to the palm's centre when hooked (palm face on the lever)
    hook_below: float = 0.12  # m below the latch's axis where the hand hooks the lever and pulls
    hook_steps: int = 10  # actions at most to settle the hook
    lead_pull: float = 0.5  # m ahead along the door's arc that the pull aims
    release: float = 1.0  # rad of the door at which the hand lets go
    back_off: float = 0.15  # m the palm backs away from the lever after letting go
    kp: float = 1000.0  # extra stiffness of the arm's servos (N/m, N m/rad), on top of the model's 200
    kd: float = 40.0  # damping added to the arm's servos (N s/m, N m s/rad), on top of the model's 20
    released_gains: tuple[float, float] = (1000.0, 20.0)  # (kp, kd) once the door is let go: kd 40, applied
    # at the action rate, makes the free arm chatter

    def describe(self) -> dict:
        return dataclasses.asdict(self)


class ScriptedDoor:
    """The door's scripted expert; ``reset(env, seed)`` before each episode (the seed is unused: the
    script is deterministic, the episode's randomness is the door's position)."""

    PHASES = ("approach", "press", "hook", "pull", "release")

    def __init__(self, settings: DoorSettings | None = None):
        self.settings = settings or DoorSettings()
        self.phase = "approach"
        self.servo: ArmServo | None = None

    def describe(self) -> dict:
        return {"expert": "ScriptedDoor", "task": "adroit-door", **self.settings.describe()}

    def reset(self, env, seed: int) -> None:
        m = env.sim.model
        s = self.settings
        self.servo = ArmServo(env, s.kp, s.kd)
        self._latch = m.joint("latch").id
        self._hinge = m.joint("door_hinge").id
        handle = env.sim.data.site_xpos[m.site("S_handle").id]
        levers = [g for g in range(m.ngeom) if m.geom_bodyid[g] == m.body("latch").id and m.geom_type[g] == 3]
        self._lever = min(levers, key=lambda g: float(np.linalg.norm(env.sim.data.geom_xpos[g] - handle)))
        self._half_lever = float(m.geom_size[self._lever][1])  # a capsule's half-length (0.1 m)
        self.phase, self._t, self._since = "approach", 0, 0
        self._roll = 0.0
        self._target: np.ndarray | None = None
        self._hook = self._away = None
        self._fingers = [n for n in self.servo.names if n[-2:] in ("J2", "J1", "J0") and n[:2] not in ("TH", "WR")]

    def _angle(self, d, joint: int) -> float:
        return float(d.qpos[self.servo.model.jnt_qposadr[joint]])

    def act(self, env) -> np.ndarray:
        if self.servo is None:
            raise RuntimeError("ScriptedDoor.reset(env, seed) must come before act(env)")
        s, d = self.settings, env.sim.data
        axis = d.xanchor[self._latch].copy()  # the latch's axis (world y), at the lever's root
        lever_y = float(d.geom_xpos[self._lever][1])
        latch, hinge = self._angle(d, self._latch), self._angle(d, self._hinge)
        palm = self.servo.palm_centre(d)
        if self._target is None:
            self._target = palm.copy()
        curl = s.curl
        if self.phase == "approach":
            goal = self._on_lever(axis, lever_y, latch, s.above)
            self._roll = min(s.roll, self._roll + s.roll_rate)
            if np.linalg.norm(palm - goal) < 0.02 and self._roll >= s.roll:
                self.phase = "press"
        if self.phase == "press":
            goal = self._on_lever(axis, lever_y, min(latch + s.lead, s.latch_open + 0.1), -s.depth)
            if latch > s.latch_open:
                self.phase, self._since = "hook", self._t
        if self.phase == "hook":
            # the lever's middle (half its length from the axis), hanging below the axis
            lever_x = axis[0] + self._half_lever * np.cos(latch)
            goal = np.array([lever_x + s.side, lever_y - s.in_front, axis[2] - s.hook_below])
            if np.linalg.norm(palm - goal) < 0.015 or self._t - self._since > s.hook_steps:
                self.phase = "pull"
                self._hook = self.servo.offset_of(d, np.array([lever_x, lever_y, palm[2]]))
        if self.phase == "pull":
            here = self.servo.palm_point(d, self._hook)
            radius = d.geom_xpos[self._lever] - d.xanchor[self._hinge]
            tangent = np.array([-radius[1], radius[0], 0.0]) / np.linalg.norm(radius[:2])
            goal = here + s.lead_pull * tangent
            goal[2] = axis[2] - s.hook_below
            if hinge > s.release:
                self.phase = "release"
                away = palm - d.geom_xpos[self._lever]
                away[2] = 0.0
                self._away = palm + s.back_off * away / np.linalg.norm(away)
                self.servo.kp, self.servo.kd = s.released_gains
        if self.phase == "release":
            curl, goal = (0.0, 0.0, 0.0), self._away
        step = goal - self._target
        self._target = self._target + step * min(1.0, s.speed / max(float(np.linalg.norm(step)), 1e-9))
        fixed = {"ARRz": self._roll, "WRJ1": 0.0, "WRJ0": 0.0}
        offset = self._hook if self.phase == "pull" else None
        targets = self.servo.solve(d, self._target, fixed, offset)
        self._t += 1
        return self.servo.action(env, targets, {n: curl[("J2", "J1", "J0").index(n[-2:])] for n in self._fingers})

    def _on_lever(self, axis: np.ndarray, lever_y: float, angle: float, height: float) -> np.ndarray:
        """The palm's centre with its lower edge ``height`` above the lever turned to ``angle``, ``reach``
        from the axis."""
        s = self.settings
        return np.array([axis[0] + s.reach * np.cos(angle), lever_y - s.in_front,
                         axis[2] - s.reach * np.sin(angle) + s.edge + height])


HAMMER_JOINTS = ("ARRx", "ARRy", "WRJ1", "WRJ0")  # the hammer's arm pitches and yaws; the wrist yaws and flexes
THUMB = ("THJ4", "THJ3", "THJ2", "THJ1", "THJ0")


@dataclass(frozen=True)
class HammerSettings:
    grip_yaw: float = -0.15  # rad of the arm's yaw (ARRy) at the grasp: the hand over the handle's far end
    grip_wrist: float = 0.175  # rad of the wrist's yaw (WRJ1, its upper limit) at the grasp
    flex: float = 0.4  # rad of the wrist's flexion (WRJ0) while grasping and lifting: the palm over the handle
    down: float = 0.22  # rad of the arm's pitch (ARRx) that lowers the open hand onto the handle
    reach_rate: float = 0.03  # rad an action each arm and wrist joint moves to its grasping angle
    settle: int = 3  # actions the hand rests on the handle before closing
    curl: float = 1.6  # rad, every finger joint's target (J2, J1, J0) closed; the fingers stop on the handle
    thumb: tuple[float, ...] = (0.5, 1.3, 0.2, 0.5, -1.5)  # rad, THJ4 ... THJ0 closed
    close_steps: int = 8  # actions over which the hand closes
    hold: int = 10  # actions from the start of the closing to the lift
    up: float = -0.15  # rad of the arm's pitch with the hammer lifted
    lift_rate: float = 0.03  # rad an action, lifting
    lifted: int = 8  # actions from the start of the lift before aiming
    flex_range: tuple[float, float] = (0.0, 0.6)  # rad the wrist may flex while aiming and striking: the grip
    # lets the head-heavy hammer turn out of the hand beyond these
    contact: float = 0.025  # m from the head's centre to the nail head's face when they touch
    back: float = 0.06  # m behind the nail head, along the nail, where the head starts its strike
    aim_rate: float = 0.02  # rad an action each joint moves while aiming
    aim_steps: int = 25  # actions at most to aim
    strike: float = 0.04  # m an action the head's target moves along the nail: fast enough to hit
    beyond: float = 0.12  # m past the nail's goal that the strike aims: the arm keeps pushing as it gets there
    kp: float = 1000.0  # extra stiffness of the arm's servos, as the door's
    kd: float = 40.0  # damping added to the arm's servos, as the door's

    def describe(self) -> dict:
        return dataclasses.asdict(self)


class ScriptedHammer:
    """The hammer's scripted expert; ``reset(env, seed)`` before each episode. Its phases:

      1. reach: the hand open, the arm and the wrist turn (at ``reach_rate``) to yaw the hand over the handle's
         far end, flex the wrist and pitch the hand down onto the handle;
      2. grasp: the fingers and the thumb close round the handle;
      3. lift: pitch back up with the hammer;
      4. aim: the joints go, at ``aim_rate``, to the angles (found by a grid search and inverse kinematics for
         the head's centre, a point fixed in the palm's frame as the hand holds it) that put the head ``back``
         behind the nail head, on the nail's line;
      5. strike: the head's target runs along the nail at ``strike`` metres an action to ``beyond`` past the
         nail's goal; the swing's momentum drives the nail against its 2.5 N of friction, the last
         centimetre further than the arm can reach standing still.
    The nail's line is read from the board's pose, its head from the simulator (the board's height is the
    episode's randomness).
    """

    PHASES = ("reach", "grasp", "lift", "aim", "strike")

    def __init__(self, settings: HammerSettings | None = None):
        self.settings = settings or HammerSettings()
        self.phase = "reach"
        self.servo: ArmServo | None = None

    def describe(self) -> dict:
        return {"expert": "ScriptedHammer", "task": "adroit-hammer", **self.settings.describe()}

    def reset(self, env, seed: int) -> None:
        m, d = env.sim.model, env.sim.data
        s = self.settings
        self.servo = ArmServo(env, s.kp, s.kd, free=HAMMER_JOINTS, stiffened=HAMMER_JOINTS[:2],
                              limits={"WRJ0": s.flex_range})
        self._head = m.geom("head").id
        self._nail, self._goal = m.site("S_target").id, m.site("nail_goal").id
        self._along = -d.xmat[m.body("nail_board").id].reshape(3, 3)[:, 2]  # the way the nail goes in
        self._fingers = [n for n in self.servo.names if n[-2:] in ("J2", "J1", "J0") and n[:2] not in ("TH", "WR")]
        self.phase, self._t, self._since = "reach", 0, 0
        self._joints = {n: 0.0 for n in HAMMER_JOINTS}
        self._closed = 0.0
        self._aim: dict[str, float] | None = None
        self._target = self._start = self._solution = None

    def act(self, env) -> np.ndarray:
        if self.servo is None:
            raise RuntimeError("ScriptedHammer.reset(env, seed) must come before act(env)")
        s, d, q = self.settings, env.sim.data, self._joints
        elapsed = self._t - self._since
        if self.phase == "reach":
            grip = {"ARRx": s.down, "ARRy": s.grip_yaw, "WRJ1": s.grip_wrist, "WRJ0": s.flex}
            for n, v in grip.items():  # each joint steps towards its angle and lands on it exactly
                q[n] = v if abs(v - q[n]) <= s.reach_rate else q[n] + float(np.copysign(s.reach_rate, v - q[n]))
            if q != grip:
                self._since = self._t
            elif elapsed >= s.settle:
                self.phase, self._since, elapsed = "grasp", self._t, 0
        if self.phase == "grasp":
            self._closed = min(1.0, (elapsed + 1) / s.close_steps)
            if self._closed >= 1.0 and elapsed >= s.hold:
                self.phase, self._since = "lift", self._t
        elif self.phase == "lift":
            q["ARRx"] = max(s.up, q["ARRx"] - s.lift_rate)
            if q["ARRx"] <= s.up and elapsed > s.lifted:
                self.phase, self._since, elapsed = "aim", self._t, 0
        if self.phase in ("aim", "strike"):
            head = d.geom_xpos[self._head]
            offset = self.servo.offset_of(d, head)  # where the head is in the hand now
            if self.phase == "aim":
                if self._aim is None:
                    nail = d.site_xpos[self._nail]
                    self._start = nail - (s.contact + s.back) * self._along
                    self._aim = self.servo.search(d, self._start, offset)
                for n in HAMMER_JOINTS:
                    q[n] += float(np.clip(self._aim[n] - q[n], -s.aim_rate, s.aim_rate))
                if (np.linalg.norm(head - self._start) < 0.01 and elapsed > 5) or elapsed > s.aim_steps:
                    self.phase, self._since, self._target = "strike", self._t, self._start.copy()
                    self._solution = dict(self._aim)
            else:
                end = d.site_xpos[self._goal] - (s.contact - s.beyond) * self._along
                step = end - self._target
                self._target = self._target + step * min(1.0, s.strike / max(float(np.linalg.norm(step)), 1e-9))
                self._solution = self.servo.solve(d, self._target, {}, offset, iterations=40, start=self._solution)
                q.update(self._solution)
        fingers = {n: s.curl * self._closed for n in self._fingers}
        fingers.update({n: v * self._closed for n, v in zip(THUMB, s.thumb)})
        self._t += 1
        return self.servo.action(env, q, fingers)
