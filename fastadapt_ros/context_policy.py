"""A CAVIA or MAML policy and its inner loop: one policy-gradient step from a task's episodes.

The policy is a Gaussian whose mean is a ``ContextNetwork`` of the state; its log standard
deviation is one more parameter (shared by CAVIA's tasks, adapted per task by MAML). The inner
loop (thesis section 5.3) is REINFORCE on generalised advantages over a linear baseline fitted
to the same episodes, normalised per task, as in Finn et al.'s protocol. Training and the policy
node both adapt through ``adapted_parameters``, so a deployed agent adapts as it was trained to.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn
from torch.distributions import Normal

from fastadapt_ros import linear_baseline
from fastadapt_ros.gradient_adaptation import ContextNetwork, adapt


@dataclass(frozen=True)
class ContextPolicyArchitecture:
    """The network and its inner loop, as a checkpoint describes them."""

    #: "cavia" (adapt only the context) or "maml" (adapt every weight and the extra inputs).
    method: str = "cavia"
    #: CAVIA's context parameters; MAML's extra input biases (0: none).
    context_size: int = 5
    hidden: tuple[int, ...] = (100, 100)
    #: Between the hidden layers: "relu" (the thesis), "tanh", or "identity", a linear network,
    #: as CAVIA's was in the thesis's code until after its RL results (lmzintgraf/cavia 91f093a,
    #: "added nonlinearity in cavia model"); its context step moves the actions far more.
    activation: str = "relu"
    initial_log_std: float = 0.0
    #: Learn the log standard deviation shared by the tasks (the thesis); False keeps it at
    #: ``initial_log_std`` (CAVIA only: MAML adapts it with the weights). Learnt, it shrinks and
    #: the adapted return falls after a few dozen iterations (docs/results/navigation_2d.md).
    learn_std: bool = True
    #: Inner-loop step size and number of steps (each on fresh episodes).
    inner_lr: float = 1.0
    inner_steps: int = 1
    #: The step size of every step after the first, as a fraction of ``inner_lr``; the thesis's
    #: settings halve it (Finn et al.'s test protocol) for both methods; training takes one step.
    later_lr_factor: float = 1.0
    #: Episodes collected with the current parameters before each inner step.
    rollouts_per_step: int = 20
    #: Discount and GAE λ of the inner loop's advantages.
    gamma: float = 0.95
    gae_lambda: float = 1.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ContextPolicyArchitecture":
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


@dataclass
class Episodes:
    """Complete episodes of B tasks, R each: obs [B, R, T, D] (the state each action was taken
    in), actions [B, R, T, A], rewards [B, R, T]."""

    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor


class ContextPolicy(nn.Module):
    def __init__(self, arch: ContextPolicyArchitecture, obs_size: int, action_size: int):
        super().__init__()
        self.arch = arch
        self.network = ContextNetwork(arch.method, obs_size, arch.context_size, arch.hidden, action_size,
                                      arch.activation)
        log_std = torch.full((action_size,), arch.initial_log_std)
        if arch.learn_std:
            self.log_std = nn.Parameter(log_std)
        elif arch.method == "maml":
            raise ValueError("learn_std=False is for CAVIA: MAML adapts its standard deviation with its weights")
        else:
            self.register_buffer("log_std", log_std)  # in the checkpoint, not among the trained parameters

    @property
    def adapts_weights(self) -> bool:
        return self.arch.method == "maml"

    def start(self, tasks: int) -> tuple[list[torch.Tensor], torch.Tensor]:
        """Every task's parameters before adaptation: (the network's weights + [log_std], context)."""
        weights, context = self.network.start(tasks, self.log_std.dtype)
        log_std = self.log_std.expand(tasks, -1) if self.adapts_weights else self.log_std
        return [*weights, log_std], context

    def distribution(self, parameters: list[torch.Tensor], context: torch.Tensor, obs: torch.Tensor) -> Normal:
        """Action distribution for obs [B, K, D] under each task's parameters."""
        *weights, log_std = parameters
        mean = self.network.apply(weights, obs, context)
        std = log_std.exp()
        return Normal(mean, (std if std.dim() == 1 else std[:, None]).expand_as(mean))

    def task_losses(self, episodes: Episodes):
        """The inner loop's loss of each task, -mean(log π(a|s) · advantage), as a function of
        the parameters; the advantages are fixed by the episodes."""
        with torch.no_grad():
            advantages = linear_baseline.normalised_advantages(episodes.obs, episodes.rewards, self.arch.gamma,
                                                               self.arch.gae_lambda)
        obs, actions = episodes.obs.flatten(1, 2), episodes.actions.flatten(1, 2)

        def losses(parameters, context):
            log_probs = self.distribution(parameters, context, obs).log_prob(actions).sum(-1)
            return -(log_probs * advantages).mean(1)

        return losses

    def adapted_parameters(self, episodes: Episodes, parameters: list[torch.Tensor], context: torch.Tensor,
                           create_graph: bool = False, step: int = 0) -> tuple[list[torch.Tensor], torch.Tensor]:
        """Inner step ``step`` (0: the first) from (parameters, context) on each task's episodes."""
        lr = self.arch.inner_lr * (self.arch.later_lr_factor if step else 1.0)
        return adapt(self.task_losses(episodes), parameters, context, lr, 1,
                     adapt_weights=self.adapts_weights, create_graph=create_graph)
