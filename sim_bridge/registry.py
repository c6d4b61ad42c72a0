"""Task distributions by name."""
from __future__ import annotations

import importlib

from sim_bridge.task_env import TaskEnv

# Each module is imported only when one of its distributions is made: a Gridworld user never
# loads MuJoCo, nor a MuJoCo user Meta-World.
_MODULES = {
    "Gridworld": "gridworld", "SparsePointRobot": "point_robot", "Navigation2D": "point_robot",
    "HalfCheetahDir": "half_cheetah",
    "HalfCheetahVel": "half_cheetah", "AntDir": "ant", "AntGoal": "ant", "HumanoidDir": "humanoid",
    "WalkerRandParams": "walker", "TreasureMountain": "treasure_mountain",
    "MultiStageGridworld": "multi_stage_gridworld", "SparseHalfCheetahDir": "half_cheetah", "SparseAntGoal": "ant",
    "GameOfChicken": "game_of_chicken", "TreasureHunt": "treasure_hunt",
    "ML1Reach": "meta_world", "ML1Push": "meta_world", "ML1PickPlace": "meta_world",
    "SparseML1Reach": "meta_world", "SparseML1Push": "meta_world", "SparseML1PickPlace": "meta_world",
    "ML1ReachRewardV1": "meta_world", "ML1PushRewardV1": "meta_world", "ML1PickPlaceRewardV1": "meta_world",
    "ML1ReachFreshGoals": "meta_world", "ML1PushFreshGoals": "meta_world", "ML1ReachRewardV1FreshGoals": "meta_world",
    "ML1ReachHorizon150FreshGoals": "meta_world", "ML1ReachRewardV1Horizon150": "meta_world",
    "ML1ReachRewardV1Horizon150FixedObject": "meta_world", "ML1PushRewardV1Horizon150FixedObject": "meta_world",
}
ENV_IDS = tuple(_MODULES)


def env_class(env_id: str) -> type[TaskEnv]:
    if env_id not in _MODULES:
        raise ValueError(f"unknown env {env_id!r}; choose one of {', '.join(ENV_IDS)}")
    return getattr(importlib.import_module(f"sim_bridge.{_MODULES[env_id]}"), env_id)


def make_env(env_id: str) -> TaskEnv:
    return env_class(env_id)()
