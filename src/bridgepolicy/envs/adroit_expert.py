"""Experts for the Adroit tasks: sampling model-predictive control (MPPI) on the simulator itself.

No expert policy ships with gymnasium-robotics, DP3's came from VRL3 (visual RL, far beyond two CPU
cores), and the demonstration hubs are out of reach offline. The simulator is at hand, though: before
each action the planner copies the environment's physics state, rolls ``samples`` perturbations of its
current plan (``horizon`` actions, each held for the task's action repeat) forward in MuJoCo
(``mujoco.rollout``, in C), scores every rollout with a task cost that reads the simulator's state
(privileged: object poses the policy never sees), and moves the plan towards the low-cost samples
(softmax weights, Williams et al.'s MPPI). It executes the plan's first action and shifts the plan; for
the door and the hammer that action first goes through a first-order filter, which the rollouts model,
because the unfiltered first action jumps by the sampling noise every step and a policy cannot learn that.
For the hammer it plans in fewer coordinates: the arm and wrist directly, the fingers and thumb as one
grasp-closure number (``Grasp``); sampling all 26 actuators kept losing the hammer after lifting it.

The costs are the tasks' own dense rewards, negated and reweighted (in gymnasium-robotics 1.4.2 the door's
and hammer's rewards add the palm's distance to the handle where D4RL subtracted it): hand to handle and door angle for the door; palm to
hammer, head to nail and nail depth for the hammer; pen to its place, pen to target orientation and a
drop penalty for the pen. The planner's random draws come from the episode's seed, so
``collect --seed S`` gives the same demonstrations each time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np


def _site(env, d, name: str) -> np.ndarray:
    return d.site_xpos[env.model.site(name).id]


def _door_cost(env, d, w: dict) -> float:
    m = env.model
    hinge = d.qpos[m.jnt_qposadr[m.joint("door_hinge").id]]
    latch = d.qpos[m.jnt_qposadr[m.joint("latch").id]]
    reach = np.linalg.norm(_site(env, d, "S_grasp") - _site(env, d, "S_handle"))
    return w["reach"] * reach + w["open"] * (1.57 - hinge) + w["latch"] * (1.0 - min(latch, 1.0))


def _hammer_cost(env, d, w: dict) -> float:
    hammer = d.xpos[env.model.body("Object").id]
    head, nail = _site(env, d, "tool"), _site(env, d, "S_target")
    depth = np.linalg.norm(nail - _site(env, d, "nail_goal"))
    lifted = hammer[2] > 0.04 and head[2] > 0.04
    return (w["grip"] * np.linalg.norm(_site(env, d, "S_grasp") - hammer) + w["head"] * np.linalg.norm(head - nail)
            + 10.0 * depth - 2.0 * lifted - 25.0 * (depth < 0.02) - 75.0 * (depth < 0.01))


def _pen_cosine(env, d) -> float:
    o = _site(env, d, "object_top") - _site(env, d, "object_bottom")
    t = _site(env, d, "target_top") - _site(env, d, "target_bottom")
    return float(o @ t) / (np.linalg.norm(o) * np.linalg.norm(t))


def _pen_cost(env, d, w: dict) -> float:
    pen = d.xpos[env.model.body("Object").id]
    return (w["place"] * np.linalg.norm(pen - _site(env, d, "eps_ball")) + w["orient"] * (1.0 - _pen_cosine(env, d))
            + 20.0 * (pen[2] < 0.075))


def _pen_calm(env, d) -> float:
    """Less exploration as the pen nears the target's orientation, so that it stays there: the noise scale
    falls from 1 at 0.1 below full alignment to 0.2 (the pen's success threshold is a cosine of 0.95)."""
    return float(np.clip((1.0 - _pen_cosine(env, d)) / 0.1, 0.2, 1.0))


@dataclass(frozen=True)
class Grasp:
    """A one-number hand: the planner moves the ``free`` actuators itself and closes every other one along a
    line from an open posture to a closed one (a grasp synergy), so that a power grasp is one coordinate
    instead of twenty-two. Postures are in the [-1, 1] action scale; fingers' flexion joints (J2, J1, J0 of
    the four fingers) go from ``open_flex`` to ``closed_flex``, the thumb's joints to ``closed_thumb``."""

    free: tuple[str, ...]
    open_flex: float = -1.0
    closed_flex: float = 0.9
    closed_thumb: tuple[tuple[str, float], ...] = (("A_THJ4", 0.3), ("A_THJ3", 0.9), ("A_THJ2", 0.3),
                                                    ("A_THJ1", 0.3), ("A_THJ0", -0.5))

    def postures(self, names: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(indices of the free actuators, open posture, closed posture) over all actuators."""
        free = np.array([names.index(n) for n in self.free])
        opened, closed = np.zeros(len(names)), np.zeros(len(names))
        for i, n in enumerate(names):
            if n[-2:] in ("J2", "J1", "J0") and not n.startswith("A_TH"):
                opened[i], closed[i] = self.open_flex, self.closed_flex
        for n, v in self.closed_thumb:
            closed[names.index(n)] = v
        return free, opened, closed


@dataclass(frozen=True)
class PlannerSettings:
    cost: Callable
    weights: dict = field(default_factory=dict)
    samples: int = 32
    horizon: int = 8  # actions
    sigma: float = 0.25  # noise, in the [-1, 1] action scale
    temperature: float = 0.05  # of the softmax, as a fraction of the samples' cost range
    action_cost: float = 0.0  # weight of the mean squared action (keeps a hand near its rest pose)
    grasp: Grasp | None = None  # plan in a grasp synergy's coordinates instead of every actuator's
    calm: Callable | None = None  # (sim, data) -> a factor on sigma at the current state
    smoothing: float = 0.0  # the executed action: smoothing x the last one + (1 - smoothing) x the plan's
    # (a first-order filter, which the rollouts model too); 0 executes the plan's first action as it is

    def describe(self) -> dict:
        """The settings as plain data (functions by name): what a measured rate was measured with."""
        import dataclasses

        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.__name__ if callable(v) else dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v
        return out


SETTINGS: dict[str, PlannerSettings] = {
    # door and hammer execute filtered actions (smoothing 0.7) and explore wider to make up for the filter;
    # without it their executed actions were the sampling noise's (docs/adroit.md, "Smooth demonstrations")
    "adroit-door": PlannerSettings(_door_cost, {"reach": 2.0, "open": 4.0, "latch": 0.5}, sigma=0.6, smoothing=0.7),
    "adroit-hammer": PlannerSettings(_hammer_cost, {"grip": 5.0, "head": 6.0}, horizon=12, sigma=0.8, smoothing=0.7,
                                     grasp=Grasp(free=("A_ARRx", "A_ARRy", "A_WRJ1", "A_WRJ0"))),
    "adroit-pen": PlannerSettings(_pen_cost, {"place": 30.0, "orient": 4.0}, samples=48, horizon=10, sigma=0.15,
                                  action_cost=2.0, calm=_pen_calm),
}


class PlannerExpert:
    """MPPI on the simulator for one Adroit task; ``reset(env, seed)`` before each episode."""

    def __init__(self, task: str, settings: PlannerSettings | None = None):
        self.task = task
        self.settings = settings or SETTINGS[task]
        self._rng = np.random.default_rng(0)
        self._plan: np.ndarray | None = None

    def describe(self) -> dict:
        return {"expert": "PlannerExpert", "task": self.task, **self.settings.describe()}

    def reset(self, env, seed: int) -> None:
        import mujoco

        sim, grasp = env.sim, self.settings.grasp
        self._rng = np.random.default_rng(seed)
        if grasp is None:
            self._plan = np.zeros((self.settings.horizon, sim.model.nu))
        else:
            names = [sim.model.actuator(i).name for i in range(sim.model.nu)]
            self._free, self._open, self._closed = grasp.postures(names)
            self._plan = np.zeros((self.settings.horizon, len(self._free) + 1))
            self._plan[:, -1] = -1.0  # the hand starts open
        self._last = self._plan[0].copy()  # the executed action, in plan coordinates
        self._rollout_data = mujoco.MjData(sim.model)
        self._kinematics_data = mujoco.MjData(sim.model)

    def _actions(self, z: np.ndarray) -> np.ndarray:
        """Plan coordinates (..., dims) to actions (..., nu)."""
        if self.settings.grasp is None:
            return z
        closure = (z[..., -1:] + 1.0) / 2.0
        actions = self._open + closure * (self._closed - self._open)
        actions[..., self._free] = z[..., :-1]
        return actions

    def act(self, env) -> np.ndarray:
        import mujoco
        from mujoco import rollout

        if self._plan is None:
            raise RuntimeError("PlannerExpert.reset(env, seed) must come before act(env)")
        s, sim = self.settings, env.sim
        m = sim.model
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        state = np.empty(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, sim.data, state, spec)
        sigma = s.sigma * (s.calm(sim, sim.data) if s.calm is not None else 1.0)
        noise = self._rng.normal(0.0, sigma, (s.samples, *self._plan.shape))
        noise[0] = 0.0  # the current plan itself is always a candidate
        z = np.clip(self._plan[None] + noise, -1.0, 1.0)
        actions = self._actions(self._filtered(z))
        substeps = env.config.action_repeat * sim.frame_skip
        controls = np.repeat(sim.act_mean + actions * sim.act_rng, substeps, axis=1)
        states, _ = rollout.rollout(m, self._rollout_data, state, controls)
        qpos = states[:, substeps - 1::substeps, 1:1 + m.nq]  # after each action; a state row is (time, qpos, ...)
        d = self._kinematics_data
        costs = np.zeros(s.samples)
        for k in range(s.samples):
            for h in range(s.horizon):
                d.qpos[:] = qpos[k, h]
                mujoco.mj_kinematics(m, d)
                costs[k] += s.cost(sim, d, s.weights)
        costs += s.action_cost * np.mean(actions**2, axis=(1, 2)) * s.horizon
        spread = costs.max() - costs.min()
        weights = np.exp(-(costs - costs.min()) / (s.temperature * spread + 1e-9))
        weights /= weights.sum()
        self._plan = np.clip(self._plan + np.einsum("k,khu->hu", weights, z - self._plan[None]), -1.0, 1.0)
        self._last = self._filtered(self._plan[None, :1])[0, 0]
        self._plan = np.concatenate([self._plan[1:], self._plan[-1:]])
        return self._actions(self._last).astype(np.float32)

    def _filtered(self, z: np.ndarray) -> np.ndarray:
        """Plans (samples, horizon, dims) to what is executed: each action the filter's output from the one
        before it, starting from the last executed action."""
        a = self.settings.smoothing
        if not a:
            return z
        out, prev = np.empty_like(z), np.broadcast_to(self._last, z[:, 0].shape)
        for h in range(z.shape[1]):
            prev = out[:, h] = a * prev + (1.0 - a) * z[:, h]
        return out
