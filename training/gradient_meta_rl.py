"""Meta-train CAVIA or MAML in RL (thesis section 5.3), as Finn et al.'s protocol does.

    python -m training.meta_train --env Navigation2D --algorithm cavia [--set policy.context_size=2]

Each iteration draws ``tasks_per_batch`` tasks and, for each, rolls out ``rollouts_per_step``
episodes with the starting parameters (CAVIA: context 0), takes one policy-gradient step on them
(``ContextPolicy.adapted_parameters``, the step the policy node takes) and rolls out as many
episodes again with the adapted parameters. The outer update is a TRPO step on the adapted
policy's surrogate loss, differentiated through the inner step (second order unless
``first_order``), with GAE over a linear baseline fitted per task to the episodes before
adapting (the inner step's), as the thesis's code does. Every ``eval_interval`` iterations the
policy adapts to ``eval_tasks`` fixed new tasks for 0 .. ``eval_steps`` inner steps; the agent
kept in ``agent.safetensors`` is the one that did best there after the inner steps it was
trained for (as the thesis keeps its best model; ``training.evaluate`` then reports on other new
tasks), ``last.safetensors`` the latest.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from fastadapt_ros import linear_baseline
from fastadapt_ros.checkpoint import CheckpointInfo, save_checkpoint
from fastadapt_ros.context_policy import ContextPolicy, ContextPolicyArchitecture, Episodes
from fastadapt_ros.gradient_adaptation import METHODS
from sim_bridge.registry import make_env
from training.config import RunConfigRecord, describe_differences
from training.run_control import RunSetupError
from training.run_loop import LoopSchedule, run_iterations
from training.run_logger import RunLogger
from training.training_state import load_training_state, save_training_state
from training.trpo import TRPOConfig, trpo_step
from training.vec_env import make_vec_bamdp, refuse_early_ends

TRAINING_STATE = "training_state.safetensors"
#: Seeds the tasks ``training.evaluate`` reports on, with its --seed.
REPORT_TASK_STREAM = 2_000_003


@dataclass(frozen=True)
class GradientMetaConfig(RunConfigRecord):
    env_id: str = "Navigation2D"
    algorithm: str = "cavia"
    seed: int = 0
    #: Meta-iterations (outer updates); the thesis trains for 500.
    iterations: int = 500
    tasks_per_batch: int = 20
    policy: ContextPolicyArchitecture = field(default_factory=ContextPolicyArchitecture)
    trpo: TRPOConfig = field(default_factory=TRPOConfig)
    #: Treat the inner step as a constant in the outer gradient.
    first_order: bool = False
    #: How the network's layers start: "pytorch" (PyTorch's default) or "xavier" (Xavier-uniform
    #: weights and zero biases, the thesis's code's).
    weight_init: str = "pytorch"
    #: Iterations between evaluations on the fixed test tasks, after 0 .. eval_steps inner steps.
    eval_interval: int = 25
    eval_tasks: int = 40
    eval_steps: int = 3
    #: Iterations between kept copies of the agent, ``snapshots/agent-FRAMES.safetensors`` in the
    #: run directory (0: none), to probe what it had learnt at each stage.
    snapshot_interval: int = 0
    #: Wall-clock seconds between saves of the training state (and at the end and on a signal).
    save_period_s: float = 120.0
    num_threads: int = 2
    #: As TrainConfig.env_threads.
    env_threads: int = 1
    #: As TrainConfig.rollout_workers: the training episodes' environments in Ray actors.
    rollout_workers: int = 0


def default_gradient_config(env_id: str, algorithm: str) -> GradientMetaConfig:
    """The thesis's settings (section 5.3): 2D navigation with 5 context parameters, 20 tasks of
    20 rollouts; HalfCheetahDir/Vel with 50 context parameters and inner lr 10, 40 tasks of 20
    rollouts of 200 steps. MAML's inner lr is Finn et al.'s 0.1. Both methods halve their steps
    after the first (at test time; training takes one), Finn et al.'s test protocol: CAVIA's second
    step at the full lr moves the context as far as the first and overshoots, halved it gains
    (docs/results/navigation_2d.md). The discount is the thesis's code's 0.95 for navigation and
    Finn et al.'s 0.99 for the cheetah; 2 x 100 ReLU policies with PyTorch's initialisation (the
    thesis's code's Xavier one, ``weight_init``, trained a 2-context CAVIA better on Navigation2D
    and a 5-context one much worse)."""
    if algorithm not in METHODS:
        raise ValueError(f"unknown algorithm {algorithm!r}; choose one of {', '.join(METHODS)}")
    if make_env(env_id).action_spec.is_discrete:  # an unknown env is refused here, with the choices
        raise ValueError(f"{env_id} has discrete actions; CAVIA and MAML here act with a Gaussian policy")
    cheetah = env_id in ("HalfCheetahDir", "HalfCheetahVel")
    maml = algorithm == "maml"
    policy = ContextPolicyArchitecture(
        method=algorithm, context_size=0 if maml else (50 if cheetah else 5),
        inner_lr=0.1 if maml else (10.0 if cheetah else 1.0), later_lr_factor=0.5,
        gamma=0.99 if cheetah else 0.95)
    return GradientMetaConfig(env_id=env_id, algorithm=algorithm, policy=policy,
                              tasks_per_batch=40 if cheetah else 20)


class EpisodeSampler:
    """Episodes of given tasks, ``rollouts`` per task, stepped together in one process."""

    def __init__(self, env_id: str, tasks: int, rollouts: int, seed: int, threads: int = 1, workers: int = 0):
        refuse_early_ends(env_id, "CAVIA and MAML's policy gradient")  # it counts every step of an episode
        self.tasks, self.rollouts = tasks, rollouts
        self.envs = make_vec_bamdp(env_id, tasks * rollouts, 1, seed, threads, workers)
        space = self.envs.action_spec
        self.low, self.high = (torch.as_tensor(b, dtype=torch.float32) for b in (space.low, space.high))
        self.horizon = self.envs.horizon

    def sample(self, policy: ContextPolicy, tasks: np.ndarray, parameters: list[torch.Tensor],
               context: torch.Tensor, generator: torch.Generator) -> Episodes:
        """One episode per rollout of each task, acting by sampling from the policy under each
        task's (parameters, context); actions are kept as sampled and applied clipped to the box."""
        b, r = self.tasks, self.rollouts
        obs, _ = self.envs.start_tasks(np.repeat(tasks, r, axis=0))
        observations, actions, rewards = [], [], []
        with torch.no_grad():
            for _ in range(self.horizon):
                distribution = policy.distribution(parameters, context, obs.reshape(b, r, -1))
                action = distribution.mean + distribution.stddev * torch.randn(
                    distribution.mean.shape, generator=generator)
                next_obs, reward, _ = self.envs.step(torch.maximum(torch.minimum(action.reshape(b * r, -1),
                                                                                 self.high), self.low))
                observations.append(obs.reshape(b, r, -1))
                actions.append(action)
                rewards.append(reward.reshape(b, r))
                obs = next_obs
        return Episodes(torch.stack(observations, 2), torch.stack(actions, 2), torch.stack(rewards, 2))


class GradientMetaTrainer:
    def __init__(self, config: GradientMetaConfig, test_tasks: np.ndarray | None = None):
        """``test_tasks``: the evaluations' tasks, instead of ``eval_tasks`` drawn for the run."""
        self.config = config
        torch.manual_seed(config.seed)
        torch.set_num_threads(config.num_threads)
        self.generator = torch.Generator().manual_seed(config.seed)
        self.task_rng = np.random.default_rng(config.seed)
        arch = config.policy
        self.sampler = EpisodeSampler(config.env_id, config.tasks_per_batch, arch.rollouts_per_step, config.seed,
                                      threads=config.env_threads, workers=config.rollout_workers)
        spec = self.sampler.envs
        self.observation_spec, self.action_spec = spec.observation_spec, spec.action_spec
        self.policy = ContextPolicy(arch, self.observation_spec.size, self.action_spec.network_size)
        if config.weight_init == "xavier":
            for layer in self.policy.network.layers:
                nn.init.xavier_uniform_(layer.weight)
                nn.init.zeros_(layer.bias)
        elif config.weight_init != "pytorch":
            raise ValueError(f"weight_init must be pytorch or xavier, got {config.weight_init!r}")
        self.env = make_env(config.env_id)
        # The same new tasks at every evaluation (their own seed), so that the curve compares.
        if test_tasks is None:
            test_rng = np.random.default_rng(1_000_003 + config.seed)
            test_tasks = np.stack([self.env.sample_task(test_rng) for _ in range(config.eval_tasks)])
        self.test_tasks = test_tasks
        self.iteration, self.frames, self.wall_s = 0, 0, 0.0
        self.best_return, self.best_frames, self.best_state = -math.inf, 0, None

    @property
    def frames_per_iteration(self) -> int:
        return 2 * self.config.tasks_per_batch * self.config.policy.rollouts_per_step * self.sampler.horizon

    def iterate(self) -> dict[str, float]:
        config, policy = self.config, self.policy
        tasks = np.stack([self.env.sample_task(self.task_rng) for _ in range(config.tasks_per_batch)])
        start, context = policy.start(config.tasks_per_batch)
        before = self.sampler.sample(policy, tasks, start, context, self.generator)
        adapted, adapted_context = policy.adapted_parameters(before, start, context)
        after = self.sampler.sample(policy, tasks, [p.detach() for p in adapted], adapted_context.detach(),
                                    self.generator)
        obs, actions = after.obs.flatten(1, 2), after.actions.flatten(1, 2)
        with torch.no_grad():  # the outer advantages' baseline is the inner step's, fitted before adapting
            advantages = linear_baseline.normalised_advantages(after.obs, after.rewards, config.policy.gamma,
                                                               config.policy.gae_lambda, (before.obs, before.rewards))
            old = policy.distribution([p.detach() for p in adapted], adapted_context.detach(), obs)
            old_log_probs = old.log_prob(actions).sum(-1)

        def adapted_distribution():
            parameters, context = policy.start(config.tasks_per_batch)
            parameters, context = policy.adapted_parameters(before, parameters, context,
                                                            create_graph=not config.first_order)
            return policy.distribution(parameters, context, obs)

        def surrogate():
            ratio = torch.exp(adapted_distribution().log_prob(actions).sum(-1) - old_log_probs)
            return -(ratio * advantages).mean()

        step = trpo_step(list(policy.parameters()), surrogate, adapted_distribution, old, config.trpo)
        self.iteration += 1
        self.frames += self.frames_per_iteration
        returns_before, returns_after = (float(e.rewards.sum(-1).mean()) for e in (before, after))
        return {"return/before": returns_before, "return/after": returns_after, "trpo/improvement": step.improvement,
                "trpo/kl": step.kl, "trpo/step_fraction": step.step_fraction,
                "policy/log_std": float(policy.log_std.detach().mean())}

    def evaluate_and_keep(self) -> np.ndarray:
        """``evaluate`` the policy; keep it as the best if it adapts better than any before it."""
        returns = self.evaluate()
        adapted = float(returns[min(self.config.policy.inner_steps, len(returns) - 1)].mean())
        if adapted > self.best_return:
            self.best_return, self.best_frames = adapted, self.frames
            self.best_state = {k: v.detach().clone() for k, v in self.policy.state_dict().items()}
        return returns

    def evaluate(self, policy: ContextPolicy | None = None, steps: int | None = None) -> np.ndarray:
        """Mean episode return per test task after 0 .. steps inner steps, [steps + 1, tasks]."""
        return self.adapt_to_test_tasks(policy, steps)[0]

    def adapt_to_test_tasks(self, policy: ContextPolicy | None = None,
                            steps: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Each test task's mean episode return [steps + 1, tasks] and context [steps + 1, tasks, C]
        after 0 .. steps inner steps.

        Each step adapts on the episodes just collected with the parameters of the step before,
        as a deployed agent does; the test tasks and the actions' noise are the same every time.
        """
        policy = policy or self.policy
        steps = self.config.eval_steps if steps is None else steps
        config = self.config
        sampler = EpisodeSampler(config.env_id, len(self.test_tasks), config.policy.rollouts_per_step,
                                 config.seed + 1)
        generator = torch.Generator().manual_seed(config.seed + 1)
        parameters, context = policy.start(len(self.test_tasks))
        returns, contexts = [], []
        for step in range(steps + 1):
            episodes = sampler.sample(policy, self.test_tasks, parameters, context, generator)
            returns.append(episodes.rewards.sum(-1).mean(1).numpy())
            contexts.append(context.detach().numpy().copy())
            if step < steps:
                parameters, context = policy.adapted_parameters(episodes, parameters, context, step=step)
                parameters, context = [p.detach() for p in parameters], context.detach().requires_grad_()
                if policy.adapts_weights:
                    parameters = [p.requires_grad_() for p in parameters]
        return np.stack(returns), np.stack(contexts)

    def checkpoint_info(self, best: bool) -> CheckpointInfo:
        """Of the kept agent (``best``: trained for ``best_frames``; the latest before any evaluation)
        or of the latest."""
        kept = best and self.best_state is not None
        extra = {"best_adapted_eval_return": self.best_return} if kept else {}
        return CheckpointInfo(self.config.env_id, self.config.algorithm, self.config.policy, self.observation_spec,
                              self.action_spec, self.best_frames if kept else self.frames, self.config.to_dict(), extra)

    def best_policy(self) -> ContextPolicy:
        best = ContextPolicy(self.config.policy, self.observation_spec.size, self.action_spec.network_size)
        best.load_state_dict(self.best_state if self.best_state is not None else self.policy.state_dict())
        return best

    def training_state(self) -> dict:
        return {"config": self.config.to_dict(), "iteration": self.iteration, "frames": self.frames,
                "wall_s": self.wall_s,
                "policy": self.policy.state_dict(), "best_return": self.best_return, "best_frames": self.best_frames,
                "best_state": self.best_state,
                "rng": {"torch": torch.get_rng_state(), "generator": self.generator.get_state(),
                        "tasks": self.task_rng.bit_generator.state},
                "envs": self.sampler.envs.rng_states()}

    def load_training_state(self, state: dict) -> None:
        saved = GradientMetaConfig.from_dict(state["config"]).policy
        if saved != self.config.policy:
            raise ValueError("the run's saved policy architecture differs from the config's: " + describe_differences(
                saved.to_dict(), self.config.policy.to_dict(), "policy.", "saved", "now"))
        self.iteration, self.frames, self.wall_s = state["iteration"], state["frames"], state["wall_s"]
        self.policy.load_state_dict(state["policy"])
        self.best_return, self.best_frames, self.best_state = (state["best_return"], state["best_frames"],
                                                               state["best_state"])
        torch.set_rng_state(state["rng"]["torch"])
        self.generator.set_state(state["rng"]["generator"])
        self.task_rng.bit_generator.state = state["rng"]["tasks"]
        self.sampler.envs.set_rng_states(state["envs"])


def evaluation_trainer(info: CheckpointInfo, tasks: int, steps: int, seed: int) -> GradientMetaTrainer:
    """A trainer of a checkpoint's training config whose test tasks are ``tasks`` new ones (drawn
    from ``seed``, apart from those any run evaluates on, which chose its kept agent) and whose
    evaluations take ``steps`` inner steps."""
    config = replace(GradientMetaConfig.from_dict(info.training_config), eval_tasks=tasks, eval_steps=steps,
                     seed=seed, tasks_per_batch=1, num_threads=1, rollout_workers=0)
    env, rng = make_env(config.env_id), np.random.default_rng([REPORT_TASK_STREAM, seed])
    return GradientMetaTrainer(config, np.stack([env.sample_task(rng) for _ in range(tasks)]))


def evaluate_checkpoint(policy: ContextPolicy, info: CheckpointInfo, tasks: int, steps: int,
                        seed: int) -> np.ndarray:
    """Mean episode return on ``tasks`` new tasks after 0 .. ``steps`` inner steps, [steps + 1, tasks],
    as the run's evaluations measure it (sampled actions, ``rollouts_per_step`` episodes per step)."""
    return evaluation_trainer(info, tasks, steps, seed).evaluate(policy=policy)


def train(config: GradientMetaConfig, run_dir: Path, log=print, resume: bool = False) -> GradientMetaTrainer:
    """Train into ``run_dir``; with ``resume``, continue the run saved there. Raises
    ``TrainingStopped`` when SIGINT or SIGTERM stopped it (saved, to be resumed) and
    ``RunSetupError`` before writing anything when it cannot start."""
    try:
        trainer = GradientMetaTrainer(config)
        if resume:
            trainer.load_training_state(load_training_state(run_dir / TRAINING_STATE))
    except ValueError as error:
        raise RunSetupError(str(error)) from error
    if resume:
        log(f"resuming {run_dir} at iteration {trainer.iteration}, {trainer.frames:,} frames")
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(config.to_json())
    columns = ["iteration", "frames", "fps", "wall_s", "return/before", "return/after", "trpo/improvement",
               "trpo/kl", "trpo/step_fraction", "policy/log_std"]
    columns += [f"eval/after_{k}_steps" for k in range(config.eval_steps + 1)]
    logger = RunLogger(run_dir, columns, config.iterations * trainer.frames_per_iteration,
                       resume_after=trainer.iteration if resume else None, echo=log)
    previous_wall = trainer.wall_s

    def save(wall_s: float) -> None:
        trainer.wall_s = wall_s
        save_training_state(run_dir / TRAINING_STATE, trainer.training_state())
        save_checkpoint(run_dir / "agent.safetensors", trainer.best_policy(), trainer.checkpoint_info(best=True))
        save_checkpoint(run_dir / "last.safetensors", trainer.policy, trainer.checkpoint_info(best=False))

    def evaluate() -> dict:
        return {f"eval/after_{k}_steps": float(r.mean()) for k, r in enumerate(trainer.evaluate_and_keep())}

    def snapshot() -> None:
        (run_dir / "snapshots").mkdir(exist_ok=True)
        save_checkpoint(run_dir / "snapshots" / f"agent-{trainer.frames}.safetensors", trainer.policy,
                        trainer.checkpoint_info(best=False))

    schedule = LoopSchedule(config.iterations, 1, config.eval_interval, config.save_period_s, config.snapshot_interval)
    run_iterations(trainer, schedule, logger, save, evaluate, snapshot=snapshot, previous_wall=previous_wall, log=log)
    return trainer
