"""Adaptation by gradient descent (thesis chapter 5): CAVIA adapts a context vector, MAML every weight.

A ``ContextNetwork`` is an MLP whose input is extended by ``context`` numbers. Its weights and
context are passed to ``apply`` explicitly, either shared by all tasks or one copy per task, so
that the inner loop can adapt them for many tasks at once without touching the module's own:

- CAVIA: the context starts at 0 for every task and is the only thing the inner loop changes;
  the weights are learned in the outer loop (thesis section 5.2).
- MAML: the inner loop changes every weight and the context (Finn et al.'s extra input biases,
  0 or more), starting from values the outer loop learns.

``adapt`` takes the inner loop's gradient steps on per-task losses. The trainers differentiate
through it (second order); a deployed agent calls the same function on what it saw.
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import nn

METHODS = ("cavia", "maml")

#: (weights, context) -> each task's loss [B]: what the inner loop descends.
TaskLosses = Callable[[list[torch.Tensor], torch.Tensor], torch.Tensor]


class ContextNetwork(nn.Module):
    def __init__(self, method: str, inputs: int, context: int, hidden: tuple[int, ...], outputs: int,
                 activation: str = "relu"):
        super().__init__()
        if method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
        if context < (1 if method == "cavia" else 0):
            raise ValueError(f"{method} needs a context of at least {1 if method == 'cavia' else 0}, got {context}")
        self.method, self.context_size = method, context
        sizes = [inputs + context, *hidden, outputs]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes, sizes[1:]))
        activations = {"relu": torch.relu, "tanh": torch.tanh, "identity": lambda h: h}
        if activation not in activations:
            raise ValueError(f"activation must be one of {', '.join(activations)}, got {activation!r}")
        self.activation = activations[activation]
        # MAML learns where its extra inputs start; CAVIA's context starts at 0 for every task.
        self.context_init = nn.Parameter(torch.zeros(context)) if method == "maml" else None

    def weights(self) -> list[torch.Tensor]:
        return [p for layer in self.layers for p in (layer.weight, layer.bias)]

    def start(self, tasks: int, dtype: torch.dtype = torch.float32) -> tuple[list[torch.Tensor], torch.Tensor]:
        """The parameters every task starts its inner loop from: weights (MAML: a [B, ...] copy per
        task, so that each can move on its own) and contexts [B, C]."""
        if self.method == "maml":
            return [w.expand(tasks, *w.shape) for w in self.weights()], self.context_init.expand(tasks, -1)
        return self.weights(), torch.zeros(tasks, self.context_size, dtype=dtype, requires_grad=True)

    def apply(self, weights: list[torch.Tensor], x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """Outputs [B, K, out] for inputs x [B, K, in] and contexts [B, C]; a weight is [out, in]
        (shared) or [B, out, in] (one per task), a bias [out] or [B, out]."""
        h = torch.cat((x, context[:, None].expand(-1, x.shape[1], -1)), dim=-1)
        pairs = list(zip(weights[0::2], weights[1::2]))
        for i, (weight, bias) in enumerate(pairs):
            h = h @ weight.transpose(-1, -2) + (bias if bias.dim() == 1 else bias[:, None])
            if i < len(pairs) - 1:
                h = self.activation(h)
        return h


def adapt(task_losses: TaskLosses, weights: list[torch.Tensor], context: torch.Tensor, lr: float,
          steps: int = 1, adapt_weights: bool = False,
          create_graph: bool = False) -> tuple[list[torch.Tensor], torch.Tensor]:
    """``steps`` gradient steps of size ``lr`` on each task's loss, from (weights, context): on
    the context, and with ``adapt_weights`` (MAML) on the weights too.

    The tasks' losses are summed: each task's parameters (its context, and for MAML its copy of
    the weights) then receive that task's own gradient. Without ``create_graph`` the steps are
    constants to any later derivative (first order).
    """
    adapt_context = context.shape[-1] > 0
    for _ in range(steps):
        loss = task_losses(weights, context).sum()
        adapted = (weights if adapt_weights else []) + ([context] if adapt_context else [])
        grads = list(torch.autograd.grad(loss, adapted, create_graph=create_graph))
        if adapt_weights:
            weights = [w - lr * grads.pop(0) for w in weights]
        if adapt_context:
            context = context - lr * grads.pop(0)
    return weights, context
