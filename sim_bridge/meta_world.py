"""Meta-World v3 ML1 task distributions (thesis section 6.3.4, appendix D.2): reach, push, pick-place.

Tasks come from the metaworld package's own ML1 benchmark: its 50 train goals for training and
its 50 test goals for evaluation (``use_held_out_tasks``), each an object and goal position
(the benchmark's ``rand_vec``, this distribution's task vector). The benchmark is built with a
fixed seed, so every process (trainer, sim node, evaluation) sees the same two goal sets. The
goal is hidden from the observation, as ML1 defines it; the episode length is the benchmark's
(500 steps). Dense rewards are the benchmark's; the sparse variants (appendix D.2) pay 1 when
the step's ``success`` flag is set, else 0. Every step's info carries ``success``, and an
episode counts as a success if it is set at any step.

The ``FreshGoals`` variants leave the benchmark's protocol on one point, to measure what its
50 train goals cost: they train on a new task vector at every draw, made as the benchmark made
its own (uniform over the environment's reset space, the object at least 15 cm from the goal in
x-y), and evaluate on the same 50 test goals; ``ML1ReachRewardV1FreshGoals`` does so with v1's reward.
The ``Horizon150`` variants cut episodes to the 150 steps of Meta-World v1, which the thesis ran
(appendix D.2). The ``FixedObject`` variants also hold the object at the environment's start
position in every task and keep the benchmark's goals, as v1's ML1 did (it built its environments
with ``random_init`` off and varied the goal alone): ``ML1ReachRewardV1Horizon150FixedObject`` is
the thesis's protocol as far as v3 can give it. v3 draws the object too, and for reach, whose
reward ignores the object, its position tells the 50 train goals apart: an agent can learn which goal
goes with which object position instead of inferring the goal from its rewards, and that says
nothing about a test goal.

Meta-World keeps a task as a pickle of its own making (``metaworld.Task``), built here in this
process: no file is ever unpickled.
"""
from __future__ import annotations

import functools
import math
import pickle

import metaworld
import mujoco
import numpy as np
from gymnasium.spaces import Box

from fastadapt_ros.spaces import SpaceSpec
from sim_bridge.meta_world_reach_step import ReachStep
from sim_bridge.mujoco_robot import MujocoRobotMixin
from sim_bridge.task_env import TaskEnv

#: Seed of the benchmark's goal sets: fixed, so that training and evaluation agree on them.
BENCHMARK_SEED = 0
#: Reach, push and pick-place redraw a task whose object lies closer than this to the goal (x-y, m).
MIN_OBJECT_GOAL_DISTANCE = 0.15
TASK_NAMES = ("object/x", "object/y", "object/z", "goal/x", "goal/y", "goal/z")
# One frame of the observation: hand, gripper opening and two objects' pose (padded with zeros).
_FRAME = ("hand/x", "hand/y", "hand/z", "gripper/opening",
          *(f"{obj}/{part}" for obj in ("object", "object2") for part in ("x", "y", "z", "qx", "qy", "qz", "qw")))
OBSERVATION_NAMES = (*_FRAME, *(f"previous/{name}" for name in _FRAME), "goal/x", "goal/y", "goal/z")
ACTION_NAMES = ("hand/dx", "hand/dy", "hand/dz", "gripper/effort")


@functools.lru_cache(maxsize=None)
def _benchmark(name: str) -> metaworld.ML1:
    # One per process: building it steps an environment 100 times.
    return metaworld.ML1(name, seed=BENCHMARK_SEED)


def _rand_vec(task) -> np.ndarray:
    return np.asarray(pickle.loads(task.data)["rand_vec"], dtype=np.float64)


@functools.lru_cache(maxsize=None)
def benchmark_goals(name: str) -> tuple[np.ndarray, np.ndarray]:
    """The benchmark's (train, test) task vectors, [50, 6] each."""
    benchmark = _benchmark(name)
    return (np.stack([_rand_vec(t) for t in benchmark.train_tasks]),
            np.stack([_rand_vec(t) for t in benchmark.test_tasks]))


def object_quaternion(xmat) -> np.ndarray:
    """The (x, y, z, w) quaternion of a 3x3 rotation matrix (row-major, 9 numbers), as scipy's
    ``Rotation.from_matrix(m).as_quat()`` gives it: Markley's method, the same branch and sign.

    Meta-World builds its observation's object quaternion that way at every step, a third of
    its step's time; this is the same arithmetic on Python floats, 15x faster.
    """
    m = np.asarray(xmat, dtype=np.float64).reshape(3, 3).tolist()
    trace = m[0][0] + m[1][1] + m[2][2]
    i = max(range(3), key=lambda d: m[d][d])
    if m[i][i] >= trace:  # scipy's argmax over (m00, m11, m22, trace) takes the first largest
        j, k = (i + 1) % 3, (i + 2) % 3
        q = [0.0] * 4
        q[i] = 1.0 - trace + 2.0 * m[i][i]
        q[j] = m[j][i] + m[i][j]
        q[k] = m[k][i] + m[i][k]
        q[3] = m[k][j] - m[j][k]
    else:
        q = [m[2][1] - m[1][2], m[0][2] - m[2][0], m[1][0] - m[0][1], 1.0 + trace]
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return np.array([v / norm for v in q])


class _MetaWorldML1(MujocoRobotMixin, TaskEnv):
    benchmark_name: str
    sparse: bool = False
    #: Meta-World's "v2" reward (the v3 benchmark's own) or "v1", the reward of the Meta-World
    #: version the thesis used, which the v3 environments still compute on request.
    reward_function_version: str = "v2"
    #: Train on fresh draws from the benchmark's goal distribution rather than its 50 train goals.
    fresh_train_goals: bool = False
    #: Steps per episode; 0: the benchmark's (500). Meta-World v1, which the thesis ran, had 150.
    episode_length: int = 0
    #: Hold the object at the environment's start position in every task (v1's ML1) and keep the
    #: benchmark's goals, rather than the benchmark's object positions.
    fixed_object: bool = False
    default_episodes_per_task = 2
    task_names = TASK_NAMES
    reports_success = True

    def __init__(self):
        super().__init__()
        benchmark = _benchmark(self.benchmark_name)
        self._env = benchmark.train_classes[self.benchmark_name](reward_function_version=self.reward_function_version)
        if self.episode_length:
            self._env.max_path_length = self.episode_length  # the v3 environment truncates there
        self._tasks = list(benchmark.train_tasks) + list(benchmark.test_tasks)
        self._train_goals, self._test_goals = map(self._with_object_held, benchmark_goals(self.benchmark_name))
        self._goals = np.concatenate((self._train_goals, self._test_goals))
        self._sampled_goals = self._train_goals
        self.horizon = int(self._env.max_path_length)
        self.observation_space = Box(-np.inf, np.inf, shape=(len(OBSERVATION_NAMES),), dtype=np.float64)
        self.action_space = self._env.action_space
        self._env._get_curr_obs_combined_no_goal = self._one_object_frame()
        # Reach's step without the benchmark's overhead (its reward reads positions only).
        self._step = (ReachStep(self._env, self._env._get_curr_obs_combined_no_goal)
                      if self.benchmark_name == "reach-v3" else self._env.step)
        self._pads = tuple(mujoco.mj_name2id(self._env.model, mujoco.mjtObj.mjOBJ_GEOM, name)
                           for name in ("leftpad_geom", "rightpad_geom"))
        self._env.touching_object = self._pads_touch
        self.set_task(self._train_goals[0])

    def _with_object_held(self, tasks: np.ndarray) -> np.ndarray:
        if not self.fixed_object:
            return tasks
        held = tasks.copy()
        held[..., :3] = self._env.init_config["obj_init_pos"]
        return held

    def _one_object_frame(self):
        """The benchmark's ``_get_curr_obs_combined_no_goal`` for reach, push and pick-place (one
        object, body "obj" and geom "objGeom"), the same numbers without its per-step overhead:
        body lookups by name, array splits and stacks, and scipy for the quaternion (together over
        a fifth of a step). The episode test checks it against the benchmark's own environment."""
        model, data = self._env.model, self._env.data
        body = lambda name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)  # noqa: E731
        hand, right, left, obj = body("hand"), body("rightclaw"), body("leftclaw"), body("obj")
        geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "objGeom")
        size = 4 + self._env._obs_obj_max_len  # hand xyz, gripper opening, padded object slots

        def frame() -> np.ndarray:
            out = np.zeros(size)
            out[0:3] = data.xpos[hand]
            # The fingers are at most about 0.1 m apart: the opening in [0, 1].
            out[3] = np.clip(np.linalg.norm(data.xpos[right] - data.xpos[left]) / 0.1, 0.0, 1.0)
            out[4:7] = data.xpos[obj]
            out[7:11] = object_quaternion(data.geom_xmat[geom])
            return out

        return frame

    def _pads_touch(self, object_geom_id: int) -> bool:
        """The benchmark's ``touching_object`` (both gripper pads press on the object; push's and
        pick-place's reward asks at every step) with numpy over the contact arrays in place of its
        Python loops over MjContact views (a quarter of a push step). Same contacts, same order,
        same float sums."""
        data = self._env.data
        contact = data.contact
        geoms = np.stack((contact.geom1, contact.geom2))
        with_object = (geoms == object_geom_id).any(0)

        def force(pad: int) -> float:
            on_pad = with_object & (geoms == pad).any(0)
            return sum(data.efc_force[contact.efc_address[on_pad]].tolist())

        return all(0 < force(pad) for pad in self._pads)

    # The arm's joints, for joint_states (MujocoRobotMixin reads model and data).
    @property
    def model(self):
        return self._env.model

    @property
    def data(self):
        return self._env.data

    @property
    def dt(self) -> float:
        return self._env.dt

    def _observation_names(self) -> list[str]:
        return list(OBSERVATION_NAMES)

    @property
    def action_spec(self) -> SpaceSpec:
        # The hand is moved by a mocap body, so the actions are not the model's actuators.
        return SpaceSpec.box(ACTION_NAMES, self._env.action_space.low, self._env.action_space.high)

    def goal_sets(self) -> tuple[np.ndarray, np.ndarray]:
        """This distribution's (train, test) task vectors, [50, 6] each: the benchmark's, objects held where asked."""
        return self._train_goals.copy(), self._test_goals.copy()

    def finite_task_set(self, held_out: bool) -> np.ndarray:
        train, test = self.goal_sets()
        return test if held_out else train

    def use_held_out_tasks(self) -> None:
        self._sampled_goals = self._test_goals

    def sample_task(self, rng: np.random.Generator) -> np.ndarray:
        if self.fresh_train_goals and self._sampled_goals is self._train_goals:
            return self._fresh_goal(rng)
        return self._sampled_goals[rng.integers(len(self._sampled_goals))].copy()

    def _fresh_goal(self, rng: np.random.Generator) -> np.ndarray:
        # The benchmark's own draw (its environments' reset_model): uniform over the reset space,
        # redrawn until the rule holds.
        space = self._env._random_reset_space
        while True:
            task = self._with_object_held(rng.uniform(space.low, space.high))
            if self._in_goal_distribution(task):
                return task

    def _in_goal_distribution(self, task: np.ndarray) -> bool:
        """In the reset space, the object at least 15 cm from the goal in x-y."""
        space = self._env._random_reset_space
        return bool(np.all(task >= space.low) and np.all(task <= space.high)
                    and np.linalg.norm(task[:2] - task[3:5]) >= MIN_OBJECT_GOAL_DISTANCE)

    def set_task(self, task, check_support: bool = True) -> None:
        task = self._check_task(task, len(TASK_NAMES))
        matches = np.flatnonzero(np.all(np.isclose(self._goals, task, rtol=0, atol=1e-9), axis=1))
        known = matches.size > 0
        if not known and check_support and not (self.fresh_train_goals and self._in_goal_distribution(task)):
            raise ValueError(f"{self.env_id} task {task} is not one of the benchmark's train or test goals"
                             + (" nor in its goal distribution" if self.fresh_train_goals else ""))
        if known and not self.fixed_object:
            mw_task = self._tasks[matches[0]]
        else:  # a goal outside the benchmark's two sets, or one with its object held: task data with this vector
            data = pickle.loads(self._tasks[matches[0] if known else 0].data)
            data["rand_vec"] = task
            mw_task = metaworld.Task(env_name=self.benchmark_name, data=pickle.dumps(data))
        self._env.set_task(mw_task)
        self._task = task

    def get_task(self) -> np.ndarray:
        return self._task.copy()

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.seed(seed)  # Meta-World's reset ignores its seed argument
        return self._env.reset()

    def step(self, action):
        obs, reward, terminated, truncated, info = self._step(np.asarray(action, dtype=np.float32))
        info = {**info, "success": bool(info["success"])}
        if self.sparse:
            reward = float(info["success"])
        return obs, float(reward), terminated, truncated, info

    def close(self):
        self._env.close()


def _ml1(env_id: str, name: str, sparse: bool, reward_function_version: str = "v2",
         fresh_train_goals: bool = False, episode_length: int = 0, fixed_object: bool = False) -> type[_MetaWorldML1]:
    what = ("sparse reward: 1 on success, else 0" if sparse else
            "the benchmark's dense reward" if reward_function_version == "v2" else "Meta-World v1's dense reward")
    if episode_length:
        what += f"; {episode_length}-step episodes"
    if fresh_train_goals:
        what += "; trained on fresh goals from its distribution, tested on its test goals"
    if fixed_object:
        what += "; the object held at its start position, as in v1"
    return type(env_id, (_MetaWorldML1,), {"env_id": env_id, "benchmark_name": name, "sparse": sparse,
                                          "reward_function_version": reward_function_version,
                                          "fresh_train_goals": fresh_train_goals, "episode_length": episode_length,
                                          "fixed_object": fixed_object,
                                          "__doc__": f"Meta-World ML1 {name} ({what}).",
                                          "__module__": __name__})


ML1Reach = _ml1("ML1Reach", "reach-v3", False)
ML1Push = _ml1("ML1Push", "push-v3", False)
ML1PickPlace = _ml1("ML1PickPlace", "pick-place-v3", False)
SparseML1Reach = _ml1("SparseML1Reach", "reach-v3", True)
SparseML1Push = _ml1("SparseML1Push", "push-v3", True)
SparseML1PickPlace = _ml1("SparseML1PickPlace", "pick-place-v3", True)
ML1ReachRewardV1 = _ml1("ML1ReachRewardV1", "reach-v3", False, "v1")
ML1PushRewardV1 = _ml1("ML1PushRewardV1", "push-v3", False, "v1")
ML1PickPlaceRewardV1 = _ml1("ML1PickPlaceRewardV1", "pick-place-v3", False, "v1")
ML1ReachFreshGoals = _ml1("ML1ReachFreshGoals", "reach-v3", False, fresh_train_goals=True)
ML1PushFreshGoals = _ml1("ML1PushFreshGoals", "push-v3", False, fresh_train_goals=True)
ML1ReachRewardV1FreshGoals = _ml1("ML1ReachRewardV1FreshGoals", "reach-v3", False, "v1", fresh_train_goals=True)
ML1ReachHorizon150FreshGoals = _ml1("ML1ReachHorizon150FreshGoals", "reach-v3", False, fresh_train_goals=True,
                                    episode_length=150)
ML1ReachRewardV1Horizon150 = _ml1("ML1ReachRewardV1Horizon150", "reach-v3", False, "v1", episode_length=150)
ML1ReachRewardV1Horizon150FixedObject = _ml1("ML1ReachRewardV1Horizon150FixedObject", "reach-v3", False, "v1",
                                             episode_length=150, fixed_object=True)
ML1PushRewardV1Horizon150FixedObject = _ml1("ML1PushRewardV1Horizon150FixedObject", "push-v3", False, "v1",
                                            episode_length=150, fixed_object=True)
