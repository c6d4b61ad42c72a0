"""WalkerRandParams, the meta-RL benchmark of thesis section 6.3.3: walk forwards with
randomised physics.

As the rand-param benchmark the thesis ran (``Walker2DRandParamsEnv`` of the code variBAD ships,
from ProMP), on gymnasium's Walker2d (v5 model, MuJoCo 3): per task every body mass, every
element of every body's inertia and every element of every geom's friction (sliding,
torsional, rolling) is scaled by 1.5^u, and every joint damping by 1.3^u (the benchmark's base
for damping), each u uniform in [-3, 3] on its own. Elements that are 0 in the model (the world
body's mass and inertia, the root joints' damping) are left out: scaling them changes nothing.
The task vector is those scales, one named element each. After a task's parameters are set,
MuJoCo recomputes the model's derived constants (``mj_setConst``), which the benchmark, on
mujoco-py, left at the default model's. A step is 8 of v5's 2 ms physics steps: the benchmark's
16 ms (its older model's 4 ms steps, 4 to an action). v5's model gives both feet friction 1.9,
where the benchmark's gave the right foot 0.9; the scales multiply v5's values.

Reward: forward velocity + 1 alive - 1e-3 |a|². Observation (17): joint positions without the
root x, joint velocities clipped to [-10, 10]. The episode terminates when the walker falls
(torso height outside (0.8, 2) m or its angle outside (-1, 1) rad), else runs H = 200 steps.
"""
from __future__ import annotations

import mujoco
import numpy as np
from gymnasium.envs.mujoco.walker2d_v5 import Walker2dEnv
from gymnasium.spaces import Box

from sim_bridge.mujoco_robot import MujocoRobotMixin, qpos_names, qvel_names
from sim_bridge.task_env import TaskEnv

LOG_SCALE_LIMIT = 3.0
#: Scale bases per model field: the benchmark's.
SCALE_BASES = {"body_mass": 1.5, "body_inertia": 1.5, "dof_damping": 1.3, "geom_friction": 1.5}
ALIVE_BONUS = 1.0
CTRL_COST_WEIGHT = 1e-3
HEALTHY_HEIGHT = (0.8, 2.0)
HEALTHY_ANGLE = (-1.0, 1.0)
MAX_VELOCITY = 10.0
FRAME_SKIP = 8


def _element_names(model: mujoco.MjModel, field: str) -> list[str]:
    """One name per element of ``model.<field>``, in its flat order."""
    if field == "body_mass":
        return [f"body_mass/{model.body(b).name}" for b in range(model.nbody)]
    if field == "body_inertia":
        return [f"body_inertia/{model.body(b).name}/{axis}" for b in range(model.nbody) for axis in "xyz"]
    if field == "dof_damping":
        return [f"dof_damping/{name.removeprefix('qvel/')}" for name in qvel_names(model)]
    return [f"geom_friction/{model.geom(g).name}/{kind}" for g in range(model.ngeom)
            for kind in ("sliding", "torsional", "rolling")]


class WalkerRandParams(MujocoRobotMixin, TaskEnv, Walker2dEnv):
    env_id = "WalkerRandParams"
    horizon = 200
    default_episodes_per_task = 2
    terminates_early = True

    def __init__(self):
        Walker2dEnv.__init__(self, frame_skip=FRAME_SKIP)
        self.observation_space = Box(-np.inf, np.inf, shape=(len(self._observation_names()),), dtype=np.float64)
        # (field, flat indices into it, its default values there, scale base) of every scaled element.
        self._scaled, names = [], []
        for field, base in SCALE_BASES.items():
            default = getattr(self.model, field).ravel().copy()
            kept = np.flatnonzero(default != 0)
            self._scaled.append((field, kept, default[kept], base))
            element_names = _element_names(self.model, field)
            names += [element_names[i] for i in kept]
        self.task_names = tuple(names)
        self._bases = np.concatenate([np.full(len(kept), base) for _, kept, _, base in self._scaled])
        self._scales = np.ones(len(names))

    def _observation_names(self) -> list[str]:
        return qpos_names(self.model)[1:] + qvel_names(self.model)

    def _get_obs(self):
        return np.concatenate((self.data.qpos[1:], np.clip(self.data.qvel, -MAX_VELOCITY, MAX_VELOCITY)))

    def sample_task(self, rng: np.random.Generator) -> np.ndarray:
        return self._bases ** rng.uniform(-LOG_SCALE_LIMIT, LOG_SCALE_LIMIT, len(self._bases))

    def set_task(self, task, check_support: bool = True) -> None:
        task = self._check_task(task, len(self.task_names))
        if check_support:
            exponents = np.log(task) / np.log(self._bases) if np.all(task > 0) else np.full(len(task), np.inf)
            outside = np.flatnonzero(np.abs(exponents) > LOG_SCALE_LIMIT + 1e-9)
            if outside.size:
                i = outside[0]
                raise ValueError(f"WalkerRandParams scale {self.task_names[i]} = {task[i]} lies outside "
                                 f"[{self._bases[i]}^-{LOG_SCALE_LIMIT:g}, {self._bases[i]}^{LOG_SCALE_LIMIT:g}]")
        start = 0
        for field, kept, default, _ in self._scaled:
            getattr(self.model, field).reshape(-1)[kept] = default * task[start:start + len(kept)]
            start += len(kept)
        mujoco.mj_setConst(self.model, mujoco.MjData(self.model))  # its own data: the walker stays where it is
        self._scales = task.copy()

    def get_task(self) -> np.ndarray:
        return self._scales.copy()

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        x_before = float(self.data.qpos[0])
        self.do_simulation(action, self.frame_skip)
        x, height, angle = (float(v) for v in self.data.qpos[0:3])
        velocity = (x - x_before) / self.dt
        ctrl_cost = CTRL_COST_WEIGHT * float(action @ action)
        reward = velocity + ALIVE_BONUS - ctrl_cost
        healthy = HEALTHY_HEIGHT[0] < height < HEALTHY_HEIGHT[1] and HEALTHY_ANGLE[0] < angle < HEALTHY_ANGLE[1]
        info = {"x_position": x, "x_velocity": velocity, "reward_ctrl": -ctrl_cost}
        return self._get_obs(), reward, not healthy, False, info
