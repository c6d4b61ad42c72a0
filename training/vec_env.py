"""Many BAMDPs of one task distribution stepped together in one process, as batched tensors.

All environments share the horizon, so episode and BAMDP boundaries fall on the same step
everywhere; the rollout relies on that and checks it. Where an episode can end early (a walker
that fell), the environment waits out the episode's remaining steps in an absorbing state: it is
not stepped, repeats its last observation with reward 0, and ``stepped`` says so. That is the
episodic task as it is (nothing follows a fall in that episode), kept in lockstep; the trainer
leaves those steps out of its losses, so its agent learns what it would with the next episode
started at once, as the sim node starts it. A distribution with array dynamics (``ArrayTaskEnv``)
is stepped for all environments in one call; the others one environment after another, in
``threads`` threads (MuJoCo releases the GIL while it steps).
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from sim_bridge.bamdp import MultiEpisodeEnv, StepResult
from sim_bridge.registry import env_class, make_env
from sim_bridge.task_env import ArrayTaskEnv


class VecBAMDP:
    def __init__(self, env_id: str, num_envs: int, episodes_per_task: int, seed: int, held_out: bool = False,
                 fixed_tasks: np.ndarray | None = None, threads: int = 1, first_index: int = 0):
        """``held_out``: draw tasks from the distribution's held-out test set, where it has one.
        ``fixed_tasks`` [num_envs, task size]: env i runs task i throughout, in the support or not
        (for probes that move a task off the distribution). ``threads``: step the environments in
        that many threads, each its share of them (the same steps: each env's depend on it alone).
        ``first_index``: these are envs ``first_index`` onwards of a larger batch, seeded as there
        (a rollout worker's share, ``training.rollout_workers``)."""
        if threads < 1:
            raise ValueError(f"env_threads must be at least 1, got {threads}")
        if fixed_tasks is not None and len(fixed_tasks) != num_envs:
            raise ValueError(f"{len(fixed_tasks)} fixed tasks for {num_envs} environments")
        self.envs = []
        for i in range(num_envs):
            env = make_env(env_id)
            if held_out:
                env.use_held_out_tasks()
            fixed = None if fixed_tasks is None else fixed_tasks[i]
            self.envs.append(MultiEpisodeEnv(env, episodes_per_task, seed=seed * 10_000 + first_index + i,
                                             fixed_task=fixed, outside_support=fixed is not None))
        first = self.envs[0].env
        self.observation_spec, self.action_spec = first.observation_spec, first.action_spec
        self.horizon = first.horizon
        self.episodes_per_task = episodes_per_task
        self.bamdp_steps = episodes_per_task * first.horizon
        self.reports_success = first.reports_success
        self.terminates_early = first.terminates_early
        self.other_agent_actions = first.other_agent_actions
        #: The environments' dynamics as arrays, where the distribution has them: the per-env
        #: wrappers then only draw tasks and count episodes.
        self._dynamics = type(first).Dynamics() if isinstance(first, ArrayTaskEnv) else None
        self._t = 0
        self._last_results: list[StepResult] = []
        #: Which envs took the last step; the others had ended their episode before it.
        self.stepped = torch.ones(num_envs, dtype=torch.bool)
        self._last_obs: list[np.ndarray] = []
        threads = min(threads, num_envs) if self._dynamics is None else 1
        self._shares = [list(share) for share in np.array_split(np.arange(num_envs), threads)]
        self._pool = ThreadPoolExecutor(threads, thread_name_prefix="env") if threads > 1 else None

    def __len__(self) -> int:
        return len(self.envs)

    def start_tasks(self, tasks: np.ndarray | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """A new task in every env: its own draw, or env i on ``tasks[i]`` (in the support)."""
        if tasks is None:
            return self._starts([env.start_task() for env in self.envs])
        return self._starts([env.start_task(task) for env, task in zip(self.envs, tasks)])

    def next_episodes(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self._starts([env.next_episode() for env in self.envs])

    def step(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, bool]:
        """Step every env with (already clipped) actions.

        Returns next observations [N, D], rewards [N] and whether the episode ended (for all: an
        env whose episode ended early waits in its absorbing state until the horizon).
        """
        values = actions.numpy()
        if self._dynamics is not None:
            obs, rewards = self._dynamics.step(values)
            self._t += 1
            return (torch.as_tensor(obs, dtype=torch.float32), torch.as_tensor(rewards, dtype=torch.float32),
                    self._t >= self.horizon)
        actions = [int(a) for a in values] if self.action_spec.is_discrete else list(values.astype(np.float64))
        if self.terminates_early:
            return self._step_until_horizon(actions)
        results = self._step_envs(actions, range(len(self)))
        self._last_results = results
        done = {r.done for r in results}
        if len(done) != 1:
            raise RuntimeError("episodes ended on different steps: all envs must share one fixed horizon")
        return self._obs(results), torch.tensor([r.reward for r in results], dtype=torch.float32), done.pop()

    def _step_envs(self, actions: list, indices) -> list[StepResult]:
        """Step envs ``indices`` (all, in this order, unless some ended early), in the threads."""
        if self._pool is None:
            return [self.envs[i].step(actions[i]) for i in indices]
        keep = set(indices)
        shares = self._pool.map(lambda share: [self.envs[i].step(actions[i]) for i in share if i in keep],
                                self._shares)
        return [result for share in shares for result in share]

    def _step_until_horizon(self, actions: list) -> tuple[torch.Tensor, torch.Tensor, bool]:
        live = [i for i in range(len(self)) if not self._ended[i]]
        self.stepped = torch.as_tensor(~self._ended)
        self._t += 1
        rewards = np.zeros(len(self))
        for i, result in zip(live, self._step_envs(actions, live)):
            if result.truncated != (self._t >= self.horizon):
                raise RuntimeError("an episode was cut short before its horizon: only a termination may end it")
            self._last_obs[i], rewards[i] = result.obs, result.reward
            self._last_results[i] = result
            self._ended[i] = result.terminated
        obs = torch.as_tensor(np.stack(self._last_obs), dtype=torch.float32)
        return obs, torch.as_tensor(rewards, dtype=torch.float32), self._t >= self.horizon

    @property
    def last_infos(self) -> list[dict]:
        """Each env's info of the last step (Meta-World's carries ``success``)."""
        if self._dynamics is not None:
            infos = self._dynamics.infos()
            return [{k: v[i].item() for k, v in infos.items()} for i in range(len(self))]
        return [r.info for r in self._last_results]

    def other_actions(self) -> torch.Tensor:
        """The other agent's move in every env's last step, [N] (where there is another agent)."""
        return torch.tensor([info["other_action"] for info in self.last_infos], dtype=torch.long)

    def tasks(self) -> torch.Tensor:
        """The current task of every env, [N, task size] (for the oracle and for plots)."""
        return torch.as_tensor(np.stack([env.task for env in self.envs]), dtype=torch.float32)

    def exact_beliefs(self) -> torch.Tensor:
        """Every env's exact posterior over its tasks so far, [N, belief size] (the belief oracle's input)."""
        return torch.as_tensor(np.stack([env.env.exact_belief() for env in self.envs]), dtype=torch.float32)

    def rng_states(self) -> list[dict]:
        """Every env's random state (task draws, resets), for a training state."""
        return [env.rng_state() for env in self.envs]

    def set_rng_states(self, states: list[dict]) -> None:
        for env, state in zip(self.envs, states):
            env.set_rng_state(state)

    @staticmethod
    def _obs(results: list[StepResult]) -> torch.Tensor:
        return torch.as_tensor(np.stack([r.obs for r in results]), dtype=torch.float32)

    def _starts(self, results: list[StepResult]):
        new_task = torch.tensor([r.new_task for r in results])
        self.stepped = torch.ones(len(self), dtype=torch.bool)
        if self.terminates_early:  # an episode starts: every env is in it
            self._t, self._ended = 0, np.zeros(len(self), dtype=bool)
            self._last_obs, self._last_results = [r.obs for r in results], list(results)
        if self._dynamics is None:
            return self._obs(results), new_task
        self._t = 0
        obs = self._dynamics.reset(np.stack([env.task for env in self.envs]))
        return torch.as_tensor(obs, dtype=torch.float32), new_task


def refuse_early_ends(env_id: str, what: str) -> None:
    """One line where ``what`` (a method) cannot train on ``env_id``'s episodes that end early."""
    if env_class(env_id).terminates_early:
        raise ValueError(f"{env_id} ends episodes early (when the robot falls), which {what} does not handle yet")


def make_vec_bamdp(env_id: str, num_envs: int, episodes_per_task: int, seed: int, threads: int = 1,
                   workers: int = 0):
    """A trainer's environments: in this process, or in ``workers`` Ray actors (``training.rollout_workers``)."""
    if workers:
        from training.rollout_workers import RemoteVecBAMDP  # imports Ray: only where asked for

        return RemoteVecBAMDP(env_id, num_envs, episodes_per_task, seed, workers, threads=threads)
    return VecBAMDP(env_id, num_envs, episodes_per_task, seed, threads=threads)
