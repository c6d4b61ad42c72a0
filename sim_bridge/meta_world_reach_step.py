"""Meta-World v3 reach's step, the benchmark's numbers at a lower cost.

The benchmark's ``SawyerXYZEnv.step`` with ``SawyerReachEnvV3``'s reward (v2, or v1's on request)
spends a good part of a step around MuJoCo's physics: named-site lookups, moving a goal marker
that the next ``mj_forward`` moves back, array splits and stacks, and a general tolerance function
for one float. This makes the same MuJoCo calls (``mj_step``, ``mj_rnePostConstraint``, then
``mj_forward``, which also sets the next step's solver warm start), so the simulator's state is
the benchmark's, and computes the rest directly. The episode test in ``test/test_meta_world.py``
checks every observation, reward and info value against the benchmark's own environment, bit for
bit, over two episodes.
"""
from __future__ import annotations

import mujoco
import numpy as np

#: The gripper's fixed orientation, as the benchmark sets it at every step.
_MOCAP_QUAT = np.array([1.0, 0.0, 1.0, 0.0])
#: Reach succeeds, and its v2 reward peaks, within this distance of the goal (m).
_TARGET_RADIUS = 0.05
#: The v2 reward's long-tail sigmoid is 0.1 at the margin: 1 / ((d * scale)² + 1) with this scale.
_LONG_TAIL_SCALE = float(np.sqrt(1 / 0.1 - 1))
#: v1's reward constants (Meta-World v1's ``SawyerReachPushPickPlaceEnv``).
_V1_SCALE, _V1_WIDE, _V1_NARROW = 1000, 0.01, 0.001


class ReachStep:
    """``step(action)`` for one benchmark reach environment ``env`` (v3)."""

    def __init__(self, env, frame):
        """``frame()``: the current frame of the observation (hand, gripper, object pose)."""
        self.env, self.frame = env, frame
        site = lambda name: mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_SITE, name)  # noqa: E731
        self._right, self._left = site("rightEndEffector"), site("leftEndEffector")

    def __call__(self, action: np.ndarray):
        env, model, data = self.env, self.env.model, self.env.data
        if action.shape != (4,):
            raise ValueError(f"Actions should be size 4, got {action.shape}")
        # The benchmark's set_xyz_action, then its check of the episode's end.
        delta = np.clip(action[:3], -1, 1) * env.action_scale
        mocap = data.mocap_pos + delta[None]
        mocap[0, :] = np.clip(mocap[0, :], env.mocap_low, env.mocap_high)
        data.mocap_pos = mocap
        data.mocap_quat = _MOCAP_QUAT
        if env.curr_path_length >= env.max_path_length:
            raise ValueError("You must reset the env manually once truncate==True")
        data.ctrl[:] = (action[-1], -action[-1])
        mujoco.mj_step(model, data, nstep=env.frame_skip)
        mujoco.mj_rnePostConstraint(model, data)
        env.curr_path_length += 1
        mujoco.mj_forward(model, data)

        frame = self.frame()
        goal = np.zeros(3) if env._partially_observable else env._target_pos
        obs = np.concatenate((frame, env._prev_obs, goal))
        env._prev_obs = frame
        space = env.sawyer_observation_space
        obs = np.clip(obs, space.low, space.high)
        env._last_stable_obs = obs
        reward, reach_dist, in_place = self._reward()
        info = {"success": float(reach_dist <= _TARGET_RADIUS), "near_object": reach_dist, "grasp_success": 1.0,
                "grasp_reward": reach_dist, "in_place_reward": in_place, "obj_to_target": reach_dist,
                "unscaled_reward": reward}
        return obs.copy(), reward, False, env.curr_path_length == env.max_path_length, info

    def _reward(self) -> tuple[float, float, float]:
        """(reward, fingertips' distance to the goal, in-place term): the benchmark's
        ``compute_reward``, with the same float operations in the same order."""
        env, sites = self.env, self.env.data.site_xpos
        target = env._target_pos
        tcp = (sites[self._right] + sites[self._left]) / 2.0
        distance = np.linalg.norm(tcp - target)
        if env.reward_function_version == "v2":
            distance = float(distance)
            margin = float(np.linalg.norm(env.hand_init_pos - target))
            if distance <= _TARGET_RADIUS:  # distances are never below the bound's lower end, 0
                in_place = 1.0
            elif margin == 0:
                in_place = 0.0
            else:
                scaled = (distance - _TARGET_RADIUS) / margin * _LONG_TAIL_SCALE
                in_place = 1 / (scaled**2 + 1)  # a power, as NumPy scalars take it: not always scaled * scaled
            return 10 * in_place, distance, in_place
        reward = _V1_SCALE * (env.maxReachDist - distance) + _V1_SCALE * (
            np.exp(-(distance**2) / _V1_WIDE) + np.exp(-(distance**2) / _V1_NARROW))
        return float(max(reward, 0)), float(distance), 0.0
