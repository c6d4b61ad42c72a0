"""The vectorised BAMDPs stepped in Ray actors (``--set rollout_workers=N``).

Each of N actors holds a contiguous share of the run's environments with the seeds they have in
one process (``VecBAMDP``'s ``first_index``), so the trajectories, and so the trained weights,
are the same with workers as without. The agent's batched step stays in the trainer. Every call
goes to all actors at once and waits for all: a step costs the slowest share's step plus a round
trip, which pays only where stepping the environments is most of a rollout (Meta-World, Ant;
``benchmarks/trainer_speed.py --set rollout_workers=N``). The actors run in a Ray instance of the
run's own on its machine, on loopback (``training.ray_runtime``), also when the run is one of a
sweep's (a step's round trip to another node would cost more than it saves). They ask Ray for no
CPUs: give such a run a sweep's ``--cpus-per-run`` that counts them.
"""
from __future__ import annotations

import numpy as np
import torch

from training.ray_runtime import start_ray
from training.vec_env import VecBAMDP


class EnvShard:
    """One actor's share of the environments: envs ``first`` to ``first + count - 1``."""

    def __init__(self, env_id: str, first: int, count: int, episodes_per_task: int, seed: int, threads: int):
        self.envs = VecBAMDP(env_id, count, episodes_per_task, seed, threads=threads, first_index=first)

    def spec(self) -> dict:
        e = self.envs
        return {"observation_spec": e.observation_spec, "action_spec": e.action_spec, "horizon": e.horizon,
                "episodes_per_task": e.episodes_per_task, "bamdp_steps": e.bamdp_steps,
                "reports_success": e.reports_success, "other_agent_actions": e.other_agent_actions,
                "terminates_early": e.terminates_early}

    def step(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, bool, torch.Tensor]:
        """``VecBAMDP.step`` and which envs took it, in one round trip."""
        return (*self.envs.step(actions), self.envs.stepped)

    def call(self, method: str, *args):
        result = getattr(self.envs, method)
        return result(*args) if callable(result) else result


class RemoteVecBAMDP:
    """``VecBAMDP``'s interface over ``workers`` actors, each stepping its share of ``num_envs``."""

    def __init__(self, env_id: str, num_envs: int, episodes_per_task: int, seed: int, workers: int,
                 threads: int = 1):
        if not 1 <= workers <= num_envs:
            raise ValueError(f"rollout_workers must be between 0 and the {num_envs} environments, got {workers}")
        self._ray = start_ray(cpus=workers)
        # No CPU request: the run, not Ray, decides how many processes it has (a sweep asks for
        # the run's CPUs as a whole), and a request could wait forever in a small instance.
        shard = self._ray.remote(num_cpus=0)(EnvShard)
        shares = np.array_split(np.arange(num_envs), workers)
        self._counts = [len(share) for share in shares]
        self._shards = [shard.remote(env_id, int(share[0]), len(share), episodes_per_task, seed, threads)
                        for share in shares]
        for key, value in self._ray.get(self._shards[0].spec.remote()).items():
            setattr(self, key, value)
        self._num_envs = num_envs
        self.stepped = torch.ones(num_envs, dtype=torch.bool)

    def __len__(self) -> int:
        return self._num_envs

    def _each(self, method: str, per_shard_args: list[tuple] | None = None) -> list:
        args = per_shard_args or [()] * len(self._shards)
        return self._ray.get([s.call.remote(method, *a) for s, a in zip(self._shards, args)])

    def _split(self, values) -> list:
        bounds = np.cumsum([0, *self._counts])
        return [values[a:b] for a, b in zip(bounds[:-1], bounds[1:])]

    def start_tasks(self, tasks: np.ndarray | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        args = None if tasks is None else [(share,) for share in self._split(tasks)]
        self.stepped = torch.ones(self._num_envs, dtype=torch.bool)
        return self._cat(self._each("start_tasks", args))

    def next_episodes(self) -> tuple[torch.Tensor, torch.Tensor]:
        self.stepped = torch.ones(self._num_envs, dtype=torch.bool)
        return self._cat(self._each("next_episodes"))

    def step(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, bool]:
        results = self._ray.get([s.step.remote(share) for s, share in zip(self._shards, self._split(actions))])
        done = {r[2] for r in results}
        if len(done) != 1:
            raise RuntimeError("episodes ended on different steps: all envs must share one fixed horizon")
        obs, rewards = self._cat([r[:2] for r in results])
        self.stepped = torch.cat([r[3] for r in results])
        return obs, rewards, done.pop()

    @property
    def last_infos(self) -> list[dict]:
        return [info for share in self._each("last_infos") for info in share]

    def other_actions(self) -> torch.Tensor:
        return torch.cat(self._each("other_actions"))

    def tasks(self) -> torch.Tensor:
        return torch.cat(self._each("tasks"))

    def exact_beliefs(self) -> torch.Tensor:
        return torch.cat(self._each("exact_beliefs"))

    def rng_states(self) -> list[dict]:
        return [state for share in self._each("rng_states") for state in share]

    def set_rng_states(self, states: list[dict]) -> None:
        self._each("set_rng_states", [(share,) for share in self._split(states)])

    @staticmethod
    def _cat(pairs: list[tuple[torch.Tensor, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.cat([p[0] for p in pairs]), torch.cat([p[1] for p in pairs])
