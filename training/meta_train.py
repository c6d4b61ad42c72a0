"""Meta-train a variBAD (or HyperX, MeLIBA, RL², oracle; CAVIA, MAML, PEARL) agent.

    python -m training.meta_train --env Gridworld [--algorithm hyperx] [--set ppo.lr=3e-4 ...] [--out runs/NAME]

Each iteration rolls out ``ppo.num_processes`` BAMDPs in lockstep through ``Agent.step`` (the
function the policy node runs), adds the finished trajectories to the VAE buffer, trains the
VAE (encoder + reward decoder; MeLIBA's: + the other agent's action decoder instead) on its own
optimiser, then the policy with PPO on detached beliefs; HyperX adds its exploration bonuses to
the rewards (``training.exploration``). Where episodes end early (a walker that fell) the
environment waits out the episode (``training.vec_env``) and those steps count in no loss; the
BAMDP's clock, ``frames``, includes them and ``env_frames`` does not. The run directory gets
``config.json``, ``progress.csv`` and checkpoints that ``policy_node`` loads. Ctrl-C or SIGTERM
stops a run after its current iteration, saved (``--resume`` goes on from there); a second one
stops it at once, from its last periodic save.
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from fastadapt_ros.agent import Agent
from fastadapt_ros.checkpoint import CheckpointError, CheckpointInfo, load_checkpoint, save_checkpoint
from fastadapt_ros.gradient_adaptation import METHODS as GRADIENT_METHODS
from sim_bridge.registry import ENV_IDS
from training.config import ALGORITHMS, TABLES, TrainConfig, apply_overrides, default_config, describe_differences
from training import exploration, gradient_meta_rl, meliba, pearl, ppo, vae
from training.allocator import keep_freed_memory
from training.exploration import ExplorationBonuses
from training.gradient_meta_rl import GradientMetaConfig, default_gradient_config
from training.pearl import PearlConfig, default_pearl_config
from training.evaluate import default_eval_episodes, oracle_input, task_set_size, test_rollout
from training.plots import write_run_plots
from training.ppo import PPO, Rollout
from training.return_scaler import ReturnScaler
from training.run_control import RunBusy, RunLock, RunSetupError, TrainingStopped
from training.run_loop import LoopSchedule, run_iterations
from training.rollout_step import NumpyRolloutStep, has_numpy_rollout_step, limit_blas_threads
from training.run_logger import RunLogger
from training.training_state import load_optimiser_state, load_training_state, save_training_state
from training.vae import TrajectoryBuffer, elbo_loss, valid_first
from training.vec_env import make_vec_bamdp, refuse_early_ends

TRAINING_STATE = "training_state.safetensors"


class Trainer:
    def __init__(self, config: TrainConfig):
        self.config = config
        torch.manual_seed(config.seed)
        np.random.seed(config.seed)
        torch.set_num_threads(config.num_threads)
        keep_freed_memory()
        self.generator = torch.Generator().manual_seed(config.seed)
        self.envs = make_vec_bamdp(config.env_id, config.ppo.num_processes, config.episodes_per_task, config.seed,
                                   config.env_threads, config.rollout_workers)
        obs_spec, action_spec = self.envs.observation_spec, self.envs.action_spec
        self.agent = Agent(config.architecture, obs_spec, action_spec)
        decoders = [m for m in (self.agent.reward_decoder, self.agent.state_decoder, self.agent.action_decoder)
                    if m is not None]
        self._decoder_parameters = [p for m in decoders for p in m.parameters()]
        self.vae_optimiser = None if not decoders else torch.optim.Adam(
            [*self.agent.encoder.parameters(), *self._decoder_parameters], lr=config.vae.lr)
        models_other_agent = self.agent.action_decoder is not None
        if models_other_agent and not self.envs.other_agent_actions:
            raise ValueError(f"{config.env_id} has no other agent to model")
        self.vae_loss = meliba.other_action_elbo_loss if models_other_agent else elbo_loss
        self.vae_stats = meliba.STATS if models_other_agent else vae.STATS
        self._pretrained = config.vae.pretrain_len == 0
        if config.rl_loss_through_encoder and config.architecture.belief_input == "sample":
            raise ValueError("rl_loss_through_encoder recomputes the belief features, not samples of the belief: "
                             "use belief_input mean_logvar with it")
        if config.rl_loss_through_encoder and config.ppo.num_steps % self.envs.bamdp_steps:
            raise ValueError(f"rl_loss_through_encoder needs ppo.num_steps to be a multiple of the BAMDP's "
                             f"{self.envs.bamdp_steps} steps, got {config.ppo.num_steps}")
        self.ppo = PPO(self.agent.policy, config.ppo, self.agent.encoder if config.rl_loss_through_encoder else None)
        self.return_scaler = ReturnScaler(len(self.envs), config.ppo.gamma)
        bonuses = ExplorationBonuses(config.exploration, self.agent, len(self.envs), config.ppo.gamma,
                                     config.num_frames)
        self.exploration = bonuses if bonuses.enabled else None
        #: Whether episodes can end early, and so rollouts have steps that are not transitions.
        self.early_ends = self.envs.terminates_early
        if self.early_ends:
            if self.exploration is not None:
                refuse_early_ends(config.env_id, "HyperX's exploration bonuses")
            if config.ppo.num_steps % self.envs.horizon:  # a rollout must not end while an env waits
                raise ValueError(f"{config.env_id} ends episodes early: ppo.num_steps must be a multiple of its "
                                 f"horizon, {self.envs.horizon}, got {config.ppo.num_steps}")
        self.buffer = TrajectoryBuffer(config.vae.buffer_size, self.envs.bamdp_steps, obs_spec.size,
                                       action_spec.network_size, other_actions=models_other_agent,
                                       variable_lengths=self.early_ends)
        #: Step the agent in NumPy during rollouts (``training.rollout_step``) where it can be.
        self.use_numpy_step = has_numpy_rollout_step(self.agent)
        if self.use_numpy_step:
            limit_blas_threads()
        self._numpy_step: NumpyRolloutStep | None = None
        self.frames = 0
        #: The environment steps taken: ``frames`` less those waited out after early ends.
        self.env_frames = 0
        self.iteration = 0
        self._episode_returns: dict[int, list[float]] = defaultdict(list)
        # New tasks start lazily, at the first step after a BAMDP ended, so that a run saved
        # between iterations holds no half-finished BAMDP when the rollout length is a multiple
        # of the BAMDP's (it is, with the thesis settings) and resumes exactly.
        self._needs_tasks = True

    # -- rollout -------------------------------------------------------------------------------

    def _start_tasks(self) -> None:
        self._needs_tasks = False
        obs, new_task = self.envs.start_tasks()
        n = len(self.envs)
        self.obs = obs
        self.task = self._oracle_task()
        self.belief, self.out = self._agent_step(
            self.agent.prior(n), obs, self.agent.null_action(n), torch.zeros(n), torch.zeros(n, dtype=torch.bool),
            new_task)
        self._trajectory: list[dict[str, torch.Tensor]] = []
        self._trajectory_valid: list[torch.Tensor] = []
        self._episode = 0
        self._running_return = torch.zeros(n)

    def _oracle_task(self) -> torch.Tensor | None:
        return oracle_input(self.agent, self.envs)

    def _agent_step(self, belief, obs, prev_action, reward, is_transition, new_task):
        """``Agent.step`` sampling, in NumPy where the agent has a NumPy step (not an oracle's)."""
        if self._numpy_step is not None:
            return self._numpy_step(belief, obs, prev_action, reward, is_transition, new_task)
        return self.agent.step(belief, obs, prev_action, reward, is_transition, new_task, deterministic=False,
                               task=self.task)

    @torch.no_grad()
    def collect(self) -> Rollout:
        steps, n = self.config.ppo.num_steps, len(self.envs)
        # This rollout's weights and normalisers; the updates after it change them.
        self._numpy_step = NumpyRolloutStep(self.agent) if self.use_numpy_step else None
        record = defaultdict(list)
        for _ in range(steps):
            if self._needs_tasks:
                self._start_tasks()
            action = self.out.action
            record["obs"].append(self.obs)
            record["beliefs"].append(self.out.condition)
            record["actions"].append(action)
            record["log_probs"].append(self.out.log_prob)
            record["values"].append(self.out.value)
            applied = self.agent.applied_action(action)
            next_obs, reward, episode_over = self.envs.step(applied)
            stepped = self.envs.stepped
            self.task = self._oracle_task()  # the exact belief changes within a task
            transition = {"prev_obs": self.obs, "actions": self.agent.encoder_action(applied),
                          "rewards": reward, "next_obs": next_obs}
            if self.agent.action_decoder is not None:
                transition["other_actions"] = self.envs.other_actions()
            self._trajectory.append(transition)
            record["transitions"].append(transition)
            if self.early_ends:
                self._trajectory_valid.append(stepped)
                record["valid"].append(stepped)
            self._running_return += reward
            # The transition updates the belief (where there was one); the policy then acts from
            # next_obs, as the node does.
            self.belief, self.out = self._agent_step(self.belief, next_obs, applied, reward, stepped,
                                                     torch.zeros(n, dtype=torch.bool))
            bamdp_over = episode_over and self._episode + 1 == self.envs.episodes_per_task
            ppo_reward = reward
            if self.config.ppo.normalise_rewards:
                ppo_reward = self.return_scaler(reward, bamdp_over, stepped if self.early_ends else None)
            record["rewards"].append(ppo_reward)
            if self.exploration is not None:  # the hyper-state the transition reached, for the bonuses
                record["next_conditions"].append(self.agent.policy_condition(self.belief, self.task))
                record["next_belief_means"].append(self.belief.mean)
                record["next_belief_logvars"].append(self.belief.logvar)
            if episode_over:
                self._episode_returns[self._episode].extend(self._running_return.tolist())
                self._running_return.zero_()
                if bamdp_over:
                    self._finish_trajectories()
                self._episode = 0 if bamdp_over else self._episode + 1
                self._needs_tasks = bamdp_over
                if not bamdp_over:
                    # An episode start within the task: no transition, the belief is kept.
                    next_obs, new_task = self.envs.next_episodes()
                    self.task = self._oracle_task()
                    self.belief, self.out = self._agent_step(self.belief, next_obs, applied, torch.zeros(n),
                                                             torch.zeros(n, dtype=torch.bool), new_task)
            record["masks"].append(torch.full((n,), 0.0 if bamdp_over else 1.0))
            self.obs = next_obs
        transitions = record.pop("transitions")
        stacked = {k: torch.stack(v) for k, v in record.items()}
        stacked["transitions"] = {k: torch.stack([tr[k] for tr in transitions]) for k in transitions[0]}
        if self.agent.reward_decoder is not None:  # before the VAE error bonus and update decode them
            self.agent.reward_decoder.observe_rewards(stacked["transitions"]["rewards"])
        if self.exploration is not None:
            stacked["rewards"] = stacked["rewards"] + self.exploration(
                self.frames, stacked["transitions"]["next_obs"], stacked.pop("next_conditions"),
                stacked.pop("next_belief_means"), stacked.pop("next_belief_logvars"), stacked["transitions"],
                (stacked["masks"][:, 0] == 0).tolist())  # the BAMDPs (in lockstep) ended at these steps
        self.frames += steps * n
        self.env_frames += int(stacked["valid"].sum()) if self.early_ends else steps * n
        # Every BAMDP end is a time limit (an early end is an episode's, and an env waits it out).
        # After one nothing bootstraps.
        last_value = torch.zeros(n) if self._needs_tasks else self.out.value
        return Rollout(**stacked, bad_masks=stacked["masks"].clone(), last_value=last_value)

    def recompute_beliefs(self, rollout: Rollout, envs: torch.Tensor) -> torch.Tensor:
        """[T, len(envs), F] beliefs the policy acted on, recomputed by the encoder with gradients.

        The rollout holds whole BAMDPs (checked at start-up): each starts from the prior and the
        belief at step t is the posterior after the BAMDP's transitions before t.
        """
        length, tr = self.envs.bamdp_steps, rollout.transitions
        steps, n = tr["rewards"].shape[0], len(envs)
        chunks = steps // length

        def by_bamdp(x):  # [T, N, ...] -> [L, chunks * n, ...]
            x = x[:, envs]
            return x.reshape(chunks, length, n, *x.shape[2:]).transpose(0, 1).reshape(length, chunks * n, *x.shape[2:])

        prior = self.agent.prior(chunks * n)
        actions, rewards, next_obs = by_bamdp(tr["actions"]), by_bamdp(tr["rewards"]), by_bamdp(tr["next_obs"])
        if rollout.valid is not None:  # the transitions first; the steps waited out changed no belief
            valid = by_bamdp(rollout.valid)
            order = valid_first(valid)
            actions, next_obs = (x.gather(0, order[..., None].expand_as(x)) for x in (actions, next_obs))
            rewards = rewards.gather(0, order)
        posteriors = self.agent.encoder.sequence(prior, actions, rewards[..., None], self.agent.vae_states(next_obs))
        if rollout.valid is None:
            features = torch.stack([prior.features] + [p.features for p in posteriors[:-1]])
        else:  # at step t, the belief after the transitions before it
            seen = valid.long().cumsum(0) - valid.long()
            every = torch.stack([prior.features] + [p.features for p in posteriors])
            features = every.gather(0, seen[..., None].expand(-1, -1, every.shape[-1]))
        return features.reshape(length, chunks, n, -1).transpose(0, 1).reshape(steps, n, -1)

    def _finish_trajectories(self) -> None:
        trajectory = {k: torch.stack([step[k] for step in self._trajectory]) for k in self._trajectory[0]}
        self.buffer.add(trajectory, torch.stack(self._trajectory_valid) if self.early_ends else None)
        self._trajectory, self._trajectory_valid = [], []

    # -- updates -------------------------------------------------------------------------------

    def update_vae(self) -> dict[str, float]:
        c = self.config.vae
        # The oracle has no belief to learn; and until a whole trajectory is in (a BAMDP can be
        # longer than one rollout, as Meta-World's), there is nothing to train on. Every frame the
        # buffer was given counts towards precollect_len, not only those it holds: it can hold
        # fewer (table C.2). A run carried without its buffer collects them again.
        if self.vae_optimiser is None or self.buffer.size == 0 or self.buffer.frames_added < c.precollect_len:
            return {}
        stats: dict[str, float] = {}
        updates = c.num_updates if self._pretrained else c.pretrain_len
        self._pretrained = True
        for _ in range(updates):
            loss, stats = self.vae_loss(self.agent, c, self.buffer.sample(c.batch_num_trajs, self.generator),
                                        self.generator)
            self.vae_optimiser.zero_grad()
            loss.backward()
            if c.encoder_max_grad_norm > 0:
                nn.utils.clip_grad_norm_(self.agent.encoder.parameters(), c.encoder_max_grad_norm)
            if c.decoder_max_grad_norm > 0:
                nn.utils.clip_grad_norm_(self._decoder_parameters, c.decoder_max_grad_norm)
            self.vae_optimiser.step()
        return stats

    def update_policy(self, rollout: Rollout) -> dict[str, float]:
        c = self.config.ppo
        recompute = None
        if self.config.rl_loss_through_encoder:
            recompute = lambda envs: self.recompute_beliefs(rollout, envs)  # noqa: E731
        # The agent's own normalisers, as in the rollout (frozen where normalisation is off: the
        # identity with clipping); their statistics move after the update, so the update saw the
        # inputs as the rollout did.
        stats = self.ppo.update(rollout, self.agent.obs_normaliser, self.agent.belief_normaliser, self.generator,
                                recompute)
        counted = (lambda x: x) if rollout.valid is None else (lambda x: x[rollout.valid])  # noqa: E731
        if c.normalise_state:
            self.agent.obs_normaliser.update(counted(rollout.obs))
        if c.normalise_belief:
            self.agent.belief_normaliser.update(counted(rollout.beliefs))
        return stats

    def iterate(self) -> dict[str, float]:
        rollout = self.collect()
        stats = {**self.update_vae(), **self.update_policy(rollout)}
        if self.exploration is not None:
            stats.update(self.exploration.update(self.frames, self.generator))
        self.iteration += 1
        return stats

    # -- outputs -------------------------------------------------------------------------------

    def pop_episode_returns(self) -> dict[str, float]:
        returns = {f"return/episode_{k + 1}": float(np.mean(v)) for k, v in sorted(self._episode_returns.items())}
        if len(returns) == self.envs.episodes_per_task:
            returns["return/bamdp"] = sum(returns.values())
        self._episode_returns.clear()
        return returns

    def training_state(self) -> dict:
        return {
            "config": self.config.to_dict(), "frames": self.frames, "env_frames": self.env_frames,
            "iteration": self.iteration,
            "agent": self.agent.state_dict(), "ppo_optimiser": self.ppo.optimiser.state_dict(),
            "vae_optimiser": self.vae_optimiser.state_dict() if self.vae_optimiser else None,
            "return_scaler": self.return_scaler.state(), "buffer": self.buffer.state(),
            "rng": {"torch": torch.get_rng_state(), "generator": self.generator.get_state(),
                    "numpy": np.random.get_state()},
            "envs": self.envs.rng_states(),
            "episode_returns": [[k, v] for k, v in self._episode_returns.items()],
            "at_task_boundary": self._needs_tasks, "vae_pretrained": self._pretrained,
            "exploration": None if self.exploration is None else self.exploration.state(),
        }

    def load_training_state(self, state: dict, log=print) -> None:
        saved = TrainConfig.from_dict(state["config"]).architecture
        if saved != self.config.architecture:
            raise ValueError("the run's saved architecture differs from the config's: " + describe_differences(
                saved.to_dict(), self.config.architecture.to_dict(), "architecture.", "saved", "now"))
        self.frames, self.iteration = state["frames"], state["iteration"]
        self.env_frames = state.get("env_frames", self.frames)  # a save from before the count: no early ends
        self.agent.load_state_dict(state["agent"])
        load_optimiser_state(self.ppo.optimiser, state["ppo_optimiser"])
        if self.vae_optimiser is not None:
            load_optimiser_state(self.vae_optimiser, state["vae_optimiser"])
        self.return_scaler.load_state(state["return_scaler"])
        self.buffer.load_state(state["buffer"])
        torch.set_rng_state(state["rng"]["torch"])
        self.generator.set_state(state["rng"]["generator"])
        np.random.set_state(state["rng"]["numpy"])
        self.envs.set_rng_states(state["envs"])
        self._episode_returns = defaultdict(list, {k: v for k, v in state["episode_returns"]})
        self._needs_tasks = True
        self._pretrained = state["vae_pretrained"]
        if self.exploration is not None:
            self.exploration.load_state(state["exploration"])
        if "carried_at_frames" in state:
            log(f"note: carried without its buffers at {state['carried_at_frames']:,} frames; they refill from new "
                "rollouts")
        if not state["at_task_boundary"]:
            log("note: the run was saved in the middle of its BAMDPs; they restart with new tasks")

    def start_from(self, path: Path) -> None:
        """Take the agent of the checkpoint at ``path``: it must have this run's architecture and spaces."""
        agent, info = load_checkpoint(path)
        if info.architecture != self.config.architecture:
            raise ValueError(f"{path}: its agent's architecture differs from the run's (--set it to the "
                             "checkpoint's): " + describe_differences(info.architecture.to_dict(),
                                                                       self.config.architecture.to_dict(),
                                                                       "architecture.", "checkpoint", "run"))
        if (info.observation_space, info.action_space) != (self.envs.observation_spec, self.envs.action_spec):
            raise ValueError(f"{path}: its agent acts on other observations or actions than {self.config.env_id}'s")
        self.agent.load_state_dict(agent.state_dict())  # in place: the optimisers keep their parameters

    def save(self, path: Path) -> Path:
        info = CheckpointInfo(self.config.env_id, self.config.algorithm, self.config.architecture,
                              self.envs.observation_spec, self.envs.action_spec, self.frames,
                              self.config.to_dict(), {"episodes_per_task": self.config.episodes_per_task})
        return save_checkpoint(path, self.agent, info)


def train(config: TrainConfig, run_dir: Path, log=print, plots: bool = True, resume: bool = False) -> Trainer:
    """Train into ``run_dir``; with ``resume``, continue the run saved there. Raises
    ``TrainingStopped`` when SIGINT or SIGTERM stopped it early (saved, to be resumed), and
    ``RunSetupError`` before writing anything when the run cannot start."""
    previous_wall = 0.0
    try:
        trainer = Trainer(config)
        if resume:
            state = load_training_state(run_dir / TRAINING_STATE)
            trainer.load_training_state(state, log)
            previous_wall = state.get("wall_s", 0.0)
        elif config.init_from:
            trainer.start_from(Path(config.init_from))
    except (ValueError, CheckpointError) as error:
        raise RunSetupError(str(error)) from error
    if resume:
        log(f"resuming {run_dir} at iteration {trainer.iteration}, {trainer.frames:,} frames")
    elif config.init_from:
        log(f"starting from the agent in {config.init_from}")
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(config.to_json())
    frames_per_iteration = config.ppo.num_steps * config.ppo.num_processes
    iterations = planned_iterations(config)
    k, eval_episodes = config.episodes_per_task, default_eval_episodes(config.episodes_per_task)
    # A finite task set no larger than eval_tasks is rolled out once per task: the exact figure.
    finite = task_set_size(config.env_id)
    eval_tasks = None if finite is not None and finite <= config.eval_tasks else config.eval_tasks
    columns = (["iteration", "frames"] + (["env_frames"] if trainer.early_ends else []) + ["fps", "wall_s"]
               + [f"return/episode_{i + 1}" for i in range(k)]
               + ["return/bamdp"] + [f"eval/episode_{i + 1}" for i in range(eval_episodes)]
               + ([f"eval/success_{i + 1}" for i in range(eval_episodes)] if trainer.envs.reports_success else [])
               + list(trainer.vae_stats) + list(ppo.STATS) + (list(exploration.STATS) if trainer.exploration else []))
    logger = RunLogger(run_dir, columns, iterations * frames_per_iteration,
                       resume_after=trainer.iteration if resume else None, echo=log)

    def save(wall_s: float) -> None:
        # The training state first: the deployable checkpoint never runs ahead of it.
        save_training_state(run_dir / TRAINING_STATE, {**trainer.training_state(), "wall_s": wall_s})
        trainer.save(run_dir / "agent.safetensors")

    def evaluate() -> dict:
        rollout = test_rollout(trainer.agent, config.env_id, eval_tasks, eval_episodes, config.seed, deterministic=True)
        row = {f"eval/episode_{i + 1}": float(v) for i, v in enumerate(rollout.returns.mean(0))}
        if rollout.successes is not None:
            row.update({f"eval/success_{i + 1}": float(v) for i, v in enumerate(rollout.successes.mean(0))})
        return row

    def snapshot() -> None:
        (run_dir / "snapshots").mkdir(exist_ok=True)
        trainer.save(run_dir / "snapshots" / f"agent-{trainer.frames}.safetensors")

    def row_extras() -> dict:
        return {**({"env_frames": trainer.env_frames} if trainer.early_ends else {}), **trainer.pop_episode_returns()}

    schedule = LoopSchedule(iterations, config.log_interval, config.eval_interval, config.save_period_s,
                            config.snapshot_interval)
    run_iterations(trainer, schedule, logger, save, evaluate, row_extras, snapshot, previous_wall, log)
    if plots:
        write_run_plots(run_dir, tasks=config.eval_tasks, seed=config.seed)
    return trainer


#: Every algorithm ``--algorithm`` takes: the PPO-trained ones, CAVIA and MAML, and PEARL.
ALL_ALGORITHMS = (*ALGORITHMS, *GRADIENT_METHODS, "pearl")
RunConfig = TrainConfig | GradientMetaConfig | PearlConfig


def config_class(algorithm: str) -> type:
    """The config type of an algorithm's runs."""
    return GradientMetaConfig if algorithm in GRADIENT_METHODS else PearlConfig if algorithm == "pearl" else TrainConfig


def new_run_config(env_id: str, algorithm: str, table: str | None = None) -> RunConfig:
    """A new run's defaults for ``env_id`` and ``algorithm`` (and a Meta-World ``table``); ValueError
    says what is wrong with them."""
    if algorithm not in ALL_ALGORITHMS:
        raise ValueError(f"unknown algorithm {algorithm!r}; choose one of {', '.join(ALL_ALGORITHMS)}")
    if table and algorithm not in ALGORITHMS:
        raise ValueError(f"--table is for the PPO-trained algorithms, not {algorithm}")
    if algorithm in GRADIENT_METHODS:
        return default_gradient_config(env_id, algorithm)
    if algorithm == "pearl":
        return default_pearl_config(env_id)
    return default_config(env_id, algorithm, table or TABLES[0])


def planned_iterations(config: RunConfig) -> int:
    """The iterations a run of ``config`` trains for: it is finished when its saved state has them."""
    if not isinstance(config, TrainConfig):
        return config.iterations
    return math.ceil(config.num_frames / (config.ppo.num_steps * config.ppo.num_processes))


#: What a run directory holds; a directory with any of these holds a run.
RUN_FILES = ("config.json", "progress.csv", "agent.safetensors", TRAINING_STATE, "tensorboard", "snapshots")
#: What else a run writes there: CAVIA's and MAML's last agent, plots, files half written.
RUN_OUTPUTS = (*RUN_FILES, "last.safetensors", "*.png", "*.partial")


def parse_arguments(argv=None) -> tuple[RunConfig, Path, bool, bool]:
    """The run's config and directory, whether it resumes and whether it replaces the run there
    (``--overwrite``); a user's mistake exits with one line. It changes nothing on disk."""
    parser = argparse.ArgumentParser(
        prog="python -m training.meta_train", description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=f"environments: {', '.join(ENV_IDS)}\nalgorithms: {', '.join(ALL_ALGORITHMS)}\n"
               "config keys: --show-config prints the resolved config; each of its fields can be --set, "
               "e.g. --set ppo.lr=3e-4")
    parser.add_argument("--env", metavar="ENV", help="task distribution to start a run on (listed below)")
    parser.add_argument("--algorithm", default="varibad", choices=ALL_ALGORITHMS,
                        help="(default: varibad; cavia and maml adapt by gradient steps, training.gradient_meta_rl; "
                             "pearl samples from a posterior, training.pearl)")
    parser.add_argument("--table", choices=TABLES,
                        help="for Meta-World ML1, which thesis table a new run's defaults come from: the HyperX "
                             f"table's ML1 columns or variBAD's table B.4 (default: {TABLES[0]})")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config field, e.g. ppo.lr=3e-4 (repeatable)")
    parser.add_argument("--out", type=Path, help="run directory (default runs/ENV-ALGORITHM-seedN)")
    parser.add_argument("--overwrite", action="store_true", help="replace the run already in the run directory")
    parser.add_argument("--resume", type=Path, metavar="RUN_DIR",
                        help="continue the run in RUN_DIR from its last save (--set num_frames=N extends it; "
                             "CAVIA, MAML, PEARL: --set iterations=N)")
    parser.add_argument("--init-from", type=Path, metavar="CHECKPOINT",
                        help="start a new run from this checkpoint's agent (sets init_from)")
    parser.add_argument("--show-config", action="store_true",
                        help="print the resolved config (every key --set takes) as JSON and exit")
    args = parser.parse_args(argv)
    if args.resume:
        for option, given in (("--env", args.env), ("--table", args.table), ("--out", args.out),
                              ("--init-from", args.init_from), ("--overwrite", args.overwrite)):
            if given:
                parser.error(f"{option} is for a new run; --resume continues the one in {args.resume} with its "
                             "config.json (change it with --set)")
        if not (args.resume / "config.json").is_file():
            parser.error(f"no run to resume in {args.resume} (no config.json there)")
        try:
            data = json.loads((args.resume / "config.json").read_text())
            config = config_class(data.get("algorithm")).from_dict(data)
        except (ValueError, TypeError, KeyError) as error:
            parser.error(f"{args.resume / 'config.json'} is not a run's config: {error}")
    elif args.env:
        if args.init_from and args.algorithm not in ALGORITHMS:
            parser.error(f"--init-from is for the PPO-trained algorithms, not {args.algorithm}")
        try:
            config = new_run_config(args.env, args.algorithm, args.table)
        except ValueError as error:
            parser.error(str(error))
    else:
        parser.error("give --env to start a run or --resume RUN_DIR to continue one")
    try:
        config = apply_overrides(config, args.overrides)
    except (ValueError, TypeError) as error:
        parser.error(str(error))
    if args.init_from:
        config = replace(config, init_from=str(args.init_from))
    if args.show_config:
        print(config.to_json())
        parser.exit()
    run_dir = args.resume or args.out or Path("runs") / f"{config.env_id}-{config.algorithm}-seed{config.seed}"
    holds_run = False
    if not args.resume and run_dir.exists():
        holds_run = holds_a_run(run_dir)
        if not run_dir.is_dir() or (any(run_dir.iterdir()) and not holds_run):
            parser.error(f"{run_dir} is not an empty directory nor a run's; choose another --out")
        if holds_run and not args.overwrite:
            parser.error(f"{run_dir} holds a run already: continue it with --resume {run_dir}, choose another "
                         "--out, or replace it with --overwrite")
        others = [entry.name for entry in run_dir.iterdir() if not any(entry.match(p) for p in RUN_OUTPUTS)]
        if holds_run and others:
            parser.error(f"{run_dir} holds a run and files that are not a run's ({', '.join(sorted(others)[:3])}): "
                         "--overwrite would remove them; move them away or choose another --out")
    return config, run_dir, bool(args.resume), holds_run


def holds_a_run(run_dir: Path) -> bool:
    return any((run_dir / name).exists() for name in RUN_FILES)


def remove_run_files(run_dir: Path) -> None:
    """Empty a run directory that holds nothing but a run's outputs (``RUN_OUTPUTS``, checked by
    ``parse_arguments``), keeping the directory itself: its lock is held. No stale rows, events or
    snapshots stay."""
    for entry in run_dir.iterdir():
        shutil.rmtree(entry) if entry.is_dir() and not entry.is_symlink() else entry.unlink()


def main(argv=None) -> None:
    config, run_dir, resume, replace_run = parse_arguments(argv)
    try:
        with RunLock(run_dir):
            if replace_run:
                remove_run_files(run_dir)
            if isinstance(config, GradientMetaConfig):
                gradient_meta_rl.train(config, run_dir, resume=resume)
            elif isinstance(config, PearlConfig):
                pearl.train(config, run_dir, resume=resume)
            else:
                train(config, run_dir, resume=resume)
    except RunBusy as error:
        print(f"python -m training.meta_train: error: {error}", file=sys.stderr)
        raise SystemExit(RunBusy.EXIT_STATUS) from None
    except RunSetupError as error:
        raise SystemExit(f"python -m training.meta_train: error: {error}") from None
    except TrainingStopped as stopped:
        print(f"{stopped}; continue with --resume {run_dir}")
        raise SystemExit(128 + stopped.signum) from None  # the shell's code for a run ended by that signal
    print(f"checkpoint: {run_dir / 'agent.safetensors'}")


if __name__ == "__main__":
    main()
