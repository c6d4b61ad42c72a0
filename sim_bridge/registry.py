"""Task distributions by name."""
from __future__ import annotations

from sim_bridge.task_env import TaskEnv


def _constructors():
    # Imported lazily so that a Gridworld user never loads MuJoCo.
    from sim_bridge.ant import AntDir, AntGoal, SparseAntGoal
    from sim_bridge.gridworld import Gridworld
    from sim_bridge.half_cheetah import HalfCheetahDir, HalfCheetahVel, SparseHalfCheetahDir
    from sim_bridge.multi_stage_gridworld import MultiStageGridworld
    from sim_bridge.point_robot import SparsePointRobot
    from sim_bridge.treasure_mountain import TreasureMountain

    return {cls.env_id: cls for cls in (Gridworld, SparsePointRobot, HalfCheetahDir, HalfCheetahVel, AntDir,
                                        AntGoal, TreasureMountain, MultiStageGridworld, SparseHalfCheetahDir,
                                        SparseAntGoal)}


ENV_IDS = ("Gridworld", "SparsePointRobot", "HalfCheetahDir", "HalfCheetahVel", "AntDir", "AntGoal",
           "TreasureMountain", "MultiStageGridworld", "SparseHalfCheetahDir", "SparseAntGoal")


def make_env(env_id: str) -> TaskEnv:
    constructors = _constructors()
    if env_id not in constructors:
        raise ValueError(f"unknown env {env_id!r}; choose one of {', '.join(ENV_IDS)}")
    return constructors[env_id]()
