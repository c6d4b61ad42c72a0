"""HalfCheetahDir and HalfCheetahVel, the meta-RL benchmarks of thesis section 6.3.3.

Observation (20): joint positions without the root x, all joint velocities, and the torso's
centre of mass (x, y, z), as in the benchmark implementation the thesis uses (HyperX's sparse
variant explores on that x). Control cost 0.05 * |a|^2. No termination; H = 200.
SparseHalfCheetahDir is HyperX's sparse HalfCheetahDir (appendix D.3).
"""
from __future__ import annotations

import abc

import numpy as np
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv
from gymnasium.spaces import Box

from sim_bridge.mujoco_robot import MujocoRobotMixin, qpos_names, qvel_names
from sim_bridge.task_env import DirectionTaskMixin, TaskEnv

CTRL_COST_WEIGHT = 0.05
MAX_TARGET_VELOCITY = 2.0
#: Sparse HalfCheetahDir (HyperX, appendix D.3): no task reward while |x| stays within this.
SPARSE_HALF_WIDTH = 5.0


class _HalfCheetahTaskEnv(MujocoRobotMixin, TaskEnv, HalfCheetahEnv):
    horizon = 200
    default_episodes_per_task = 2

    def __init__(self):
        HalfCheetahEnv.__init__(self, ctrl_cost_weight=CTRL_COST_WEIGHT)
        size = len(self._observation_names())
        self.observation_space = Box(-np.inf, np.inf, shape=(size,), dtype=np.float64)
        # Looked up once: by name, at every step, it cost a tenth of the step.
        self._torso = self.model.body("torso").id

    def _observation_names(self) -> list[str]:
        return qpos_names(self.model)[1:] + qvel_names(self.model) + ["torso/x", "torso/y", "torso/z"]

    def _get_obs(self):
        return np.concatenate((self.data.qpos[1:], self.data.qvel, self.data.xpos[self._torso]))

    @abc.abstractmethod
    def task_reward(self, forward_velocity: float, x: float) -> float:
        """The task-dependent part of the reward, given the velocity and the x reached."""

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        x_before = float(self.data.qpos[0])
        self.do_simulation(action, self.frame_skip)
        x = float(self.data.qpos[0])
        forward_velocity = (x - x_before) / self.dt
        ctrl_cost = CTRL_COST_WEIGHT * float(action @ action)
        reward = self.task_reward(forward_velocity, x) - ctrl_cost
        info = {"x_position": x, "x_velocity": forward_velocity, "reward_ctrl": -ctrl_cost}
        return self._get_obs(), reward, False, False, info


class HalfCheetahDir(DirectionTaskMixin, _HalfCheetahTaskEnv):
    """Run forwards (direction +1) or backwards (-1): reward = direction * velocity - ctrl."""

    env_id = "HalfCheetahDir"
    def task_reward(self, forward_velocity: float, x: float) -> float:
        return self._direction * forward_velocity


class SparseHalfCheetahDir(HalfCheetahDir):
    """HyperX's sparse variant: only the control cost while |x| <= 5, the dense reward beyond.

    One episode per task: the agent must find out which way pays within it.
    """

    env_id = "SparseHalfCheetahDir"
    default_episodes_per_task = 1

    def __init__(self):
        super().__init__()
        self._revealed = False  # the dense reward, which tells the direction, has been seen

    def set_task(self, task, check_support: bool = True) -> None:
        super().set_task(task, check_support)
        self._revealed = False

    def task_reward(self, forward_velocity: float, x: float) -> float:
        if abs(x) <= SPARSE_HALF_WIDTH:
            return 0.0
        self._revealed = True
        return super().task_reward(forward_velocity, x)

    def exact_belief(self) -> np.ndarray:
        """[p(backwards), p(forwards)]: [0.5, 0.5] until a reward from beyond |x| = 5 tells the direction."""
        if not self._revealed:
            return np.array([0.5, 0.5])
        return np.array([1.0, 0.0]) if self._direction < 0 else np.array([0.0, 1.0])


class HalfCheetahVel(_HalfCheetahTaskEnv):
    """Run at a target velocity uniform in [0, 2]: reward = -|v - target| - ctrl."""

    env_id = "HalfCheetahVel"
    task_names = ("target_velocity",)

    def __init__(self):
        super().__init__()
        self._target = 1.0

    def sample_task(self, rng: np.random.Generator) -> np.ndarray:
        return np.array([rng.uniform(0.0, MAX_TARGET_VELOCITY)])

    def set_task(self, task, check_support: bool = True) -> None:
        task = self._check_task(task, 1)
        if check_support and not 0.0 <= task[0] <= MAX_TARGET_VELOCITY:
            raise ValueError(f"HalfCheetahVel target must be in [0, {MAX_TARGET_VELOCITY}], got {task[0]}")
        self._target = float(task[0])

    def get_task(self) -> np.ndarray:
        return np.array([self._target])

    def task_reward(self, forward_velocity: float, x: float) -> float:
        return -abs(forward_velocity - self._target)
