"""Meta-train PEARL (Rakelly et al. 2019), the posterior-sampling baseline of thesis figure 6.5.

    python -m training.meta_train --env HalfCheetahVel --algorithm pearl [--set meta_batch=16 ...]

Off-policy: SAC on (state, z) with twin Q critics and a value network with a slow target copy,
the context encoder trained through the critics' loss and a KL to N(0, I) (the information
bottleneck). The training tasks are a fixed set drawn from the distribution at the start, each
with a replay buffer for the RL batches and one for contexts; every iteration clears the context
buffers of the tasks it collects on and refills them with z from the prior (PEARL's protocol),
then collects more RL data with z from the posterior of a context drawn from them, then takes
``num_train_steps_per_itr`` gradient steps on ``meta_batch`` tasks at a time. Evaluation is
posterior sampling (``fastadapt_ros.pearl``): deterministic actions, the first episode of each
held-out task with z from the prior, each later one from the posterior of that task's episodes
so far.

The defaults per env are PEARL's own configs (its ``configs/*.json``); the thesis ran PEARL's
reference implementation. PEARL is heavy on a CPU: each gradient step pushes meta_batch x 256
transitions through five 300-unit networks.
"""
from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from fastadapt_ros.checkpoint import CheckpointInfo, save_checkpoint
from fastadapt_ros.pearl import MIN_VARIANCE, PearlAgent, PearlArchitecture, mlp, squashed_sample
from sim_bridge.bamdp import MultiEpisodeEnv
from sim_bridge.registry import make_env
from training.config import RunConfigRecord
from training.evaluate import HELD_OUT_SEED_OFFSET, TestRollout, task_set
from training.run_control import RunSetupError
from training.run_loop import LoopSchedule, run_iterations
from training.run_logger import RunLogger
from training.training_state import load_optimiser_state, load_training_state, save_training_state
from training.vae import gaussian_kl
from training.vec_env import VecBAMDP

TRAINING_STATE = "training_state.safetensors"


@dataclass(frozen=True)
class PearlConfig(RunConfigRecord):
    env_id: str = "HalfCheetahVel"
    algorithm: str = "pearl"
    seed: int = 0
    #: Iterations of data collection and training (PEARL's num_iterations).
    iterations: int = 500
    #: Training tasks, drawn once from the distribution (PEARL's n_train_tasks).
    num_train_tasks: int = 100
    #: Tasks per gradient step.
    meta_batch: int = 16
    #: Transitions collected on every training task with z from the prior before training.
    num_initial_steps: int = 2000
    #: Tasks collected on in each iteration.
    num_tasks_sample: int = 5
    #: Per sampled task and iteration: transitions with z from the prior (context and RL buffers),
    #: with z from the posterior (both), and with z from the posterior for the RL buffer only.
    num_steps_prior: int = 400
    num_steps_posterior: int = 0
    num_extra_rl_steps_posterior: int = 400
    num_train_steps_per_itr: int = 2000
    #: RL transitions per task in a gradient step, and context transitions per task.
    batch_size: int = 256
    embedding_batch_size: int = 64
    discount: float = 0.99
    soft_target_tau: float = 0.005
    #: The learning rate of the policy, the critics, the value network and the encoder (PEARL's
    #: four are equal).
    lr: float = 3e-4
    #: Scales the rewards in the Bellman target: SAC's inverse entropy weight.
    reward_scale: float = 5.0
    kl_lambda: float = 0.1
    #: PEARL's ``sparse_rewards``: on a sparse-reward distribution that reports the dense reward
    #: (``TaskEnv.reports_dense_reward``), the critics learn from the dense one while the encoder's
    #: context, the evaluations and the logged returns take the sparse one the agent acts under.
    dense_rl_rewards: bool = False
    #: SAC's penalties on the policy's pre-squash mean and log standard deviation.
    policy_mean_reg: float = 1e-3
    policy_std_reg: float = 1e-3
    #: Transitions kept per training task (PEARL's 1e6); memory is taken as they fill.
    buffer_size: int = 1_000_000
    architecture: PearlArchitecture = field(default_factory=PearlArchitecture)
    #: Iterations between evaluations on ``eval_tasks`` held-out tasks of ``eval_episodes`` each.
    eval_interval: int = 10
    eval_tasks: int = 30
    eval_episodes: int = 3
    log_interval: int = 1
    save_period_s: float = 300.0
    num_threads: int = 2


#: PEARL's configs per distribution, over its defaults (above).
_PEARL_SETTINGS: dict[str, dict[str, Any]] = {
    "HalfCheetahDir": dict(num_train_tasks=2, meta_batch=4, num_steps_prior=1000, num_extra_rl_steps_posterior=1000,
                           embedding_batch_size=256, eval_tasks=2),
    "HalfCheetahVel": dict(num_train_tasks=100, num_extra_rl_steps_posterior=600, embedding_batch_size=100),
    "AntDir": dict(num_train_tasks=2, meta_batch=4, num_extra_rl_steps_posterior=600, num_train_steps_per_itr=4000,
                   embedding_batch_size=256, eval_tasks=2),
    "AntGoal": dict(num_train_tasks=150, meta_batch=10, num_extra_rl_steps_posterior=600,
                    num_train_steps_per_itr=4000, embedding_batch_size=256, kl_lambda=1.0),
    "HumanoidDir": dict(num_train_tasks=100, num_extra_rl_steps_posterior=600, num_train_steps_per_itr=4000,
                        embedding_batch_size=256),
    "WalkerRandParams": dict(num_train_tasks=40, meta_batch=10, num_extra_rl_steps_posterior=600,
                             num_train_steps_per_itr=4000, embedding_batch_size=100, eval_tasks=10),
    "SparsePointRobot": dict(num_train_tasks=80, num_initial_steps=200, num_tasks_sample=10, num_steps_prior=100,
                             num_steps_posterior=900, num_extra_rl_steps_posterior=0, num_train_steps_per_itr=1000,
                             embedding_batch_size=1024, discount=0.9, reward_scale=100.0, kl_lambda=1.0,
                             dense_rl_rewards=True, eval_tasks=20, eval_episodes=5),
}


def default_pearl_config(env_id: str) -> PearlConfig:
    """PEARL's settings for ``env_id`` (Walker's context also sees s': its dynamics vary)."""
    env = make_env(env_id)  # an unknown env is refused here, with the choices
    if env.action_spec.is_discrete:
        raise ValueError(f"{env_id} has discrete actions; PEARL's SAC acts in continuous ones")
    settings = dict(_PEARL_SETTINGS.get(env_id, {}))
    if env_id == "WalkerRandParams":
        settings["architecture"] = PearlArchitecture(context_next_obs=True)
    return PearlConfig(env_id=env_id, **settings)


class TaskBuffers:
    """One replay ring per task, of (obs, action, reward, next_obs, terminal) transitions."""

    FIELDS = ("obs", "actions", "rewards", "next_obs", "terminals")

    def __init__(self, tasks: int, capacity: int, obs_size: int, action_size: int):
        self.capacity = capacity
        shapes = {"obs": (obs_size,), "actions": (action_size,), "rewards": (), "next_obs": (obs_size,),
                  "terminals": ()}
        self.data = {k: np.zeros((tasks, capacity, *shape), dtype=np.float32) for k, shape in shapes.items()}
        self.size = np.zeros(tasks, dtype=np.int64)
        self.next = np.zeros(tasks, dtype=np.int64)

    def add(self, task: int, transition: dict[str, np.ndarray]) -> None:
        i = self.next[task]
        for key in self.FIELDS:
            self.data[key][task, i] = transition[key]
        self.next[task] = (i + 1) % self.capacity
        self.size[task] = min(self.size[task] + 1, self.capacity)

    def clear(self, task: int) -> None:
        self.size[task] = self.next[task] = 0

    def sample(self, tasks: np.ndarray, n: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """n transitions of each task, with replacement: [len(tasks), n, ...]."""
        index = (rng.random((len(tasks), n)) * self.size[tasks][:, None]).astype(np.int64)
        rows = tasks[:, None]
        return {k: torch.from_numpy(v[rows, index]) for k, v in self.data.items()}

    def state(self) -> dict:
        filled = int(self.size.max(initial=0))
        return {"data": {k: v[:, :filled] for k, v in self.data.items()}, "size": self.size, "next": self.next}

    def load_state(self, state: dict) -> None:
        for key, value in state["data"].items():
            self.data[key][:, : value.shape[1]] = value
        self.size, self.next = state["size"].copy(), state["next"].copy()


class Critics(nn.Module):
    """SAC's twin Q networks and value network with its slowly following target."""

    def __init__(self, obs: int, actions: int, latent: int, layers: tuple[int, ...]):
        super().__init__()
        self.q1, self.q2 = (mlp(obs + actions + latent, layers, 1) for _ in range(2))
        self.value, self.target_value = (mlp(obs + latent, layers, 1) for _ in range(2))
        self.target_value.load_state_dict(self.value.state_dict())
        self.target_value.requires_grad_(False)

    def q(self, obs, actions, z) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([obs, actions, z], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)

    def v(self, obs, z, target: bool = False) -> torch.Tensor:
        return (self.target_value if target else self.value)(torch.cat([obs, z], dim=-1)).squeeze(-1)

    @torch.no_grad()
    def follow(self, tau: float) -> None:
        for target, source in zip(self.target_value.parameters(), self.value.parameters()):
            target.mul_(1 - tau).add_(tau * source)


def critic_losses(agent: PearlAgent, critics: Critics, config: PearlConfig, context: torch.Tensor,
                  batch: dict[str, torch.Tensor], generator: torch.Generator | None = None):
    """The bottleneck's KL and the twin critics' Bellman loss on [T, N, C] contexts and [T, B, ...]
    RL batches of T tasks, and the z [T * B, L] they used: sampled (reparameterised) from each
    task's posterior, so that the critics' loss trains the encoder."""
    tasks, rows = batch["rewards"].shape
    mean, variance = agent.posterior(context)
    kl = gaussian_kl(mean, variance.log(), torch.zeros_like(mean), torch.zeros_like(mean)).sum()
    z = agent.sample_z(mean, variance, generator)[:, None].expand(tasks, rows, -1).reshape(tasks * rows, -1)
    flat = {k: v.reshape(tasks * rows, *v.shape[2:]) for k, v in batch.items()}
    q1, q2 = critics.q(flat["obs"], flat["actions"], z)
    with torch.no_grad():
        target = (config.reward_scale * flat["rewards"]
                  + (1 - flat["terminals"]) * config.discount * critics.v(flat["next_obs"], z, target=True))
    return {"kl": kl, "q": F.mse_loss(q1, target) + F.mse_loss(q2, target)}, z, flat["obs"]


@contextmanager
def constant_weights(*modules: nn.Module):
    """The modules' weights as constants in the graphs built within: gradients pass through them to
    their inputs, and none is computed for the weights."""
    weights = [w for module in modules for w in module.parameters() if w.requires_grad]
    for weight in weights:
        weight.requires_grad_(False)
    try:
        yield
    finally:
        for weight in weights:
            weight.requires_grad_(True)


def actor_losses(agent: PearlAgent, critics: Critics, config: PearlConfig, obs: torch.Tensor, z: torch.Tensor,
                 generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """SAC's value and policy losses at states ``obs`` with z held fixed (no gradient to the encoder)."""
    z = z.detach()
    pre_mean, std = agent.policy_distribution(obs, z)
    new_actions, log_prob = squashed_sample(pre_mean, std, generator)
    with constant_weights(critics.q1, critics.q2):  # the policy's loss trains the policy alone
        new_q = torch.min(*critics.q(obs, new_actions, z))
    value_loss = F.mse_loss(critics.v(obs, z), (new_q - log_prob).detach())
    policy_loss = ((log_prob - new_q).mean() + config.policy_mean_reg * pre_mean.pow(2).mean()
                   + config.policy_std_reg * std.log().pow(2).mean())
    return {"value": value_loss, "policy": policy_loss}


class PearlTrainer:
    def __init__(self, config: PearlConfig):
        if config.num_initial_steps < 1:  # an empty buffer would be sampled as rows of zeros
            raise ValueError(f"num_initial_steps must be positive, got {config.num_initial_steps}")
        self.config = config
        torch.manual_seed(config.seed)
        torch.set_num_threads(config.num_threads)
        self.generator = torch.Generator().manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)
        env = make_env(config.env_id)
        if config.dense_rl_rewards and not env.reports_dense_reward:
            raise ValueError(f"dense_rl_rewards: {config.env_id} reports no dense reward beside its own")
        self.observation_spec, self.action_spec = env.observation_spec, env.action_spec
        self.agent = PearlAgent(config.architecture, env.observation_spec, env.action_spec)
        obs, actions, latent = env.observation_spec.size, env.action_spec.size, config.architecture.latent_dim
        self.critics = Critics(obs, actions, latent, config.architecture.layers)
        self.optimisers = {
            "policy": torch.optim.Adam(self.agent.policy.parameters(), lr=config.lr),
            "encoder": torch.optim.Adam(self.agent.encoder.parameters(), lr=config.lr),
            "q": torch.optim.Adam([*self.critics.q1.parameters(), *self.critics.q2.parameters()], lr=config.lr),
            "value": torch.optim.Adam(self.critics.value.parameters(), lr=config.lr),
        }
        # One environment per training task, its task fixed, seeded apart from the others.
        task_rng = np.random.default_rng(config.seed)
        self.tasks = np.stack([env.sample_task(task_rng) for _ in range(config.num_train_tasks)])
        self.envs = [MultiEpisodeEnv(make_env(config.env_id), 1, seed=config.seed * 10_000 + i, fixed_task=task)
                     for i, task in enumerate(self.tasks)]
        # A context buffer holds one iteration's prior (and posterior) steps, or the initial ones.
        context_capacity = max(config.num_initial_steps, config.num_steps_prior + config.num_steps_posterior, 1)
        self.rl_buffers = TaskBuffers(config.num_train_tasks, config.buffer_size, obs, actions)
        self.context_buffers = TaskBuffers(config.num_train_tasks, context_capacity, obs, actions)
        self.frames, self.iteration = 0, 0

    # -- data -------------------------------------------------------------------------------------

    @torch.no_grad()
    def collect(self, task: int, steps: int, z_from: str, context_too: bool) -> float:
        """``steps`` transitions on a training task in whole episodes (the last one cut short), a new
        z for each episode: from the prior, or from the posterior of a context drawn from the task's
        context buffer. Returns the mean return of its episodes."""
        env, taken, returns = self.envs[task], 0, []
        while taken < steps:
            if z_from == "prior" or self.context_buffers.size[task] == 0:
                mean, variance = self.agent.prior(1)
            else:
                mean, variance = self.agent.posterior(self.context_sample(np.array([task])))
            z = self.agent.sample_z(mean, variance, self.generator)
            result, episode_return = env.start_task(), 0.0
            while not result.done and taken < steps:
                obs = torch.as_tensor(result.obs, dtype=torch.float32)[None]
                squashed = self.agent.act(obs, z, deterministic=False, generator=self.generator)[0]
                result_next = env.step(self.agent.applied_action(squashed).numpy().astype(np.float64))
                transition = {"obs": result.obs, "actions": squashed.numpy(), "rewards": result_next.reward,
                              "next_obs": result_next.obs, "terminals": float(result_next.terminated)}
                if context_too:
                    self.context_buffers.add(task, transition)
                if self.config.dense_rl_rewards:
                    transition["rewards"] = result_next.info["dense_reward"]
                self.rl_buffers.add(task, transition)
                episode_return += result_next.reward
                result, taken = result_next, taken + 1
            returns.append(episode_return)
        self.frames += steps
        return float(np.mean(returns))

    def context_sample(self, tasks: np.ndarray) -> torch.Tensor:
        c = self.context_buffers.sample(tasks, self.config.embedding_batch_size, self.rng)
        return self.agent.context(c["obs"], c["actions"], c["rewards"], c["next_obs"])

    def collect_iteration(self) -> dict[str, float]:
        c = self.config
        stats = {}
        # The initial steps fill every task's buffers at the start, and again after the run was
        # carried without them (``training.carry_run``), with z from the prior as at the start.
        for task in np.flatnonzero(self.rl_buffers.size == 0):
            self.collect(task, c.num_initial_steps, "prior", context_too=True)
        for task in self.rng.choice(c.num_train_tasks, size=c.num_tasks_sample):
            self.context_buffers.clear(task)
            if c.num_steps_prior:
                stats["return/prior"] = self.collect(task, c.num_steps_prior, "prior", context_too=True)
            if c.num_steps_posterior:
                stats["return/posterior"] = self.collect(task, c.num_steps_posterior, "posterior", context_too=True)
            if c.num_extra_rl_steps_posterior:
                stats["return/posterior"] = self.collect(task, c.num_extra_rl_steps_posterior, "posterior",
                                                         context_too=False)
        return stats

    # -- training ---------------------------------------------------------------------------------

    def train_step(self) -> dict[str, float]:
        c = self.config
        tasks = self.rng.choice(c.num_train_tasks, size=c.meta_batch)
        losses, z, obs = critic_losses(self.agent, self.critics, c, self.context_sample(tasks),
                                       self.rl_buffers.sample(tasks, c.batch_size, self.rng), self.generator)
        # The encoder learns from the critics' loss and the bottleneck, then the actor's losses
        # see the critics as updated (PEARL's order).
        self._step(("encoder", "q"), c.kl_lambda * losses["kl"] + losses["q"])
        losses.update(actor_losses(self.agent, self.critics, c, obs, z, self.generator))
        self._step(("value", "policy"), losses["value"] + losses["policy"])
        self.critics.follow(c.soft_target_tau)
        return {f"pearl/{name}_loss": value.item() for name, value in losses.items()}

    def _step(self, names: tuple[str, ...], loss: torch.Tensor) -> None:
        for optimiser in self.optimisers.values():
            optimiser.zero_grad()
        loss.backward()
        for name in names:
            self.optimisers[name].step()

    def iterate(self) -> dict[str, float]:
        stats = self.collect_iteration()
        for _ in range(self.config.num_train_steps_per_itr):
            stats.update(self.train_step())
        self.iteration += 1
        return stats

    # -- saving -----------------------------------------------------------------------------------

    def training_state(self) -> dict:
        return {"config": self.config.to_dict(), "frames": self.frames, "iteration": self.iteration,
                "agent": self.agent.state_dict(), "critics": self.critics.state_dict(),
                "optimisers": {k: o.state_dict() for k, o in self.optimisers.items()},
                "rl_buffers": self.rl_buffers.state(), "context_buffers": self.context_buffers.state(),
                "rng": {"torch": torch.get_rng_state(), "generator": self.generator.get_state(),
                        "numpy": self.rng.bit_generator.state},
                "envs": [env.rng_state() for env in self.envs]}

    def load_training_state(self, state: dict, log=print) -> None:
        self.frames, self.iteration = state["frames"], state["iteration"]
        self.agent.load_state_dict(state["agent"])
        self.critics.load_state_dict(state["critics"])
        for key, optimiser in self.optimisers.items():
            load_optimiser_state(optimiser, state["optimisers"][key])
        self.rl_buffers.load_state(state["rl_buffers"])
        self.context_buffers.load_state(state["context_buffers"])
        torch.set_rng_state(state["rng"]["torch"])
        self.generator.set_state(state["rng"]["generator"])
        self.rng.bit_generator.state = state["rng"]["numpy"]
        for env, env_state in zip(self.envs, state["envs"]):
            env.set_rng_state(env_state)
        if "carried_at_frames" in state:
            log(f"note: carried without its replay buffers at {state['carried_at_frames']:,} frames; every task "
                f"collects its {self.config.num_initial_steps} initial steps again")

    def save(self, path: Path) -> Path:
        info = CheckpointInfo(self.config.env_id, "pearl", self.config.architecture, self.observation_spec,
                              self.action_spec, self.frames, self.config.to_dict(),
                              {"episodes_per_task": self.config.eval_episodes})
        return save_checkpoint(path, self.agent, info)


@torch.no_grad()
def posterior_sampling_rollout(agent: PearlAgent, env_id: str, tasks: int | None, episodes: int, seed: int,
                               deterministic: bool = True, fixed_tasks: np.ndarray | None = None,
                               train_tasks: bool = False) -> TestRollout:
    """Posterior sampling on ``tasks`` held-out tasks (or training tasks; None: each task of the
    finite set once; or ``fixed_tasks``): z drawn from the prior for the first episode, from the
    posterior of the task's transitions so far for each later one; ``deterministic``: the policy's
    mean actions. Laid out as ``training.evaluate.test_rollout``'s, on the same tasks and resets
    for the same seed, with the posterior after each message as the belief (kept as running sums
    of the factors' precisions, as the node keeps it)."""
    if tasks is None:
        if fixed_tasks is not None:
            raise ValueError("fixed_tasks are the tasks to run; leave tasks at their number")
        fixed_tasks = task_set(env_id, train_tasks)
        tasks = len(fixed_tasks)
    generator = torch.Generator().manual_seed(seed + HELD_OUT_SEED_OFFSET)
    envs = VecBAMDP(env_id, tasks, episodes, seed + HELD_OUT_SEED_OFFSET, held_out=not train_tasks,
                    fixed_tasks=fixed_tasks)
    n, latent = len(envs), agent.arch.latent_dim
    precision, weighted_means = torch.zeros(n, latent), torch.zeros(n, latent)

    def posterior() -> tuple[torch.Tensor, torch.Tensor]:
        empty = precision == 0  # no transitions yet: the prior
        variance = torch.where(empty, 1.0, 1.0 / precision.clamp(min=MIN_VARIANCE))
        return torch.where(empty, 0.0, variance * weighted_means), variance

    obs, _ = envs.start_tasks()
    no_action = torch.zeros(n, agent.action_spec.size)
    trace, rewards, actions = [(obs, *posterior())], [np.zeros(n)], [no_action]
    returns, successes = np.zeros((n, episodes)), np.zeros((n, episodes), dtype=bool)
    for episode in range(episodes):
        z = agent.sample_z(*posterior(), generator)
        for _ in range(envs.horizon):
            squashed = agent.act(obs, z, deterministic, generator)
            applied = agent.applied_action(squashed)
            next_obs, reward, _ = envs.step(applied)
            returns[:, episode] += reward.numpy()
            if envs.reports_success:
                successes[:, episode] |= [info["success"] for info in envs.last_infos]
            # An env whose episode ended early waits it out: no transition adds a factor.
            mean, variance = agent.factors(agent.context(obs, squashed, reward, next_obs))
            factor_precision = envs.stepped[:, None] / variance.clamp(min=MIN_VARIANCE)
            precision += factor_precision
            weighted_means += factor_precision * mean
            obs = next_obs
            trace.append((obs, *posterior()))
            rewards.append(reward.numpy())
            actions.append(applied)
        if episode + 1 < episodes:
            obs, _ = envs.next_episodes()
            trace.append((obs, *posterior()))
            rewards.append(np.zeros(n))
            actions.append(no_action)
    trace_obs, trace_means, trace_variances = (np.stack([entry[i].numpy() for entry in trace]) for i in range(3))
    return TestRollout(returns, envs.tasks().numpy(), trace_obs, trace_means, np.log(trace_variances),
                       np.stack(rewards), torch.stack(actions).numpy(), successes if envs.reports_success else None)


def train(config: PearlConfig, run_dir: Path, log=print, resume: bool = False) -> PearlTrainer:
    """Train into ``run_dir`` (``resume``: on from its save), as ``meta_train.train`` does."""
    previous_wall = 0.0
    try:
        trainer = PearlTrainer(config)
        if resume:
            state = load_training_state(run_dir / TRAINING_STATE)
            trainer.load_training_state(state, log)
            previous_wall = state.get("wall_s", 0.0)
    except (ValueError, KeyError) as error:
        raise RunSetupError(str(error)) from error
    if resume:
        log(f"resuming {run_dir} at iteration {trainer.iteration}, {trainer.frames:,} frames")
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(config.to_json())
    columns = (["iteration", "frames", "fps", "wall_s", "return/prior", "return/posterior"]
               + [f"eval/episode_{i + 1}" for i in range(config.eval_episodes)]
               + [f"pearl/{name}_loss" for name in ("kl", "q", "value", "policy")])
    per_iteration = config.num_tasks_sample * (config.num_steps_prior + config.num_steps_posterior
                                               + config.num_extra_rl_steps_posterior)
    total = config.num_train_tasks * config.num_initial_steps + config.iterations * per_iteration
    logger = RunLogger(run_dir, columns, total, resume_after=trainer.iteration if resume else None, echo=log)

    def save(wall_s: float) -> None:
        save_training_state(run_dir / TRAINING_STATE, {**trainer.training_state(), "wall_s": wall_s})
        trainer.save(run_dir / "agent.safetensors")

    def evaluate() -> dict:
        returns = posterior_sampling_rollout(trainer.agent, config.env_id, config.eval_tasks, config.eval_episodes,
                                             config.seed).returns
        return {f"eval/episode_{i + 1}": float(v) for i, v in enumerate(returns.mean(0))}

    schedule = LoopSchedule(config.iterations, config.log_interval, config.eval_interval, config.save_period_s)
    run_iterations(trainer, schedule, logger, save, evaluate, previous_wall=previous_wall, log=log)
    return trainer
