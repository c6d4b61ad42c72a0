"""Trust-region policy optimisation's update (Schulman et al., 2015) for a diagonal Gaussian
policy and any differentiable surrogate loss: the outer loop of CAVIA and MAML in RL (thesis
section 5.3).

The step direction solves F x = g by conjugate gradient, where g is the surrogate's gradient and
F the Hessian of the mean KL from the policy the data was collected with, taken where the two
policies coincide; it is scaled to the trust region's edge and shrunk by a backtracking line
search until the surrogate improves and the KL stays within ``max_kl``.

There the KL's gradient with respect to the distribution's parameters is zero, so its Hessian
with respect to the policy's parameters is exactly the Gauss-Newton matrix Jᵀ M J: J the Jacobian
of the distribution's means and log standard deviations (through whatever inner loop produces
them), M the Gaussian's Fisher information, 1/σ² per mean and 2 per log standard deviation. Each
product F v is then two backward passes through one graph built once, which for CAVIA and MAML is
1.6-1.9x faster than differentiating the KL's gradient again (``benchmarks/trpo_fisher.py``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch.distributions import Normal, kl_divergence
from torch.nn.utils import parameters_to_vector, vector_to_parameters


@dataclass(frozen=True)
class TRPOConfig:
    max_kl: float = 1e-2
    cg_iterations: int = 10
    cg_damping: float = 1e-5
    line_search_steps: int = 15
    backtrack_ratio: float = 0.8


def conjugate_gradient(matrix_vector: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor, iterations: int,
                       tolerance: float = 1e-10) -> torch.Tensor:
    """x with A x ≈ b for a symmetric positive-definite A known through ``matrix_vector``."""
    x = torch.zeros_like(b)
    residual, direction = b.clone(), b.clone()
    squared = residual @ residual
    for _ in range(iterations):
        a_direction = matrix_vector(direction)
        step = squared / (direction @ a_direction)
        x = x + step * direction
        residual = residual - step * a_direction
        new_squared = residual @ residual
        if new_squared < tolerance:
            break
        direction = residual + (new_squared / squared) * direction
        squared = new_squared
    return x


def mean_kl(new: Normal, old: Normal) -> torch.Tensor:
    """KL(new || old) averaged over every element, the action's dimensions too, as the thesis's
    code does: ``max_kl`` bounds the KL per dimension."""
    return kl_divergence(new, old).mean()


def kl_hessian_vector_product(parameters: list[torch.Tensor], distribution: Callable[[], Normal],
                              old: Normal) -> Callable[[torch.Tensor], torch.Tensor]:
    """v -> H v, H the Hessian of ``mean_kl(distribution(), old)`` in ``parameters`` at the point
    where ``distribution()`` equals ``old``, as Jᵀ M J (see the module's docstring)."""
    new = distribution()
    count = new.mean.numel()
    pairs = [(new.mean, 1.0 / (old.variance * count)), (new.scale.log(), torch.full_like(new.mean, 2.0 / count))]
    # A fixed standard deviation (CAVIA's ``learn_std=False``) has no Jacobian.
    outputs, fisher = zip(*[(o, m) for o, m in pairs if o.requires_grad])
    # Jᵀ u is linear in the dummy u, so J v is the gradient of (Jᵀ u)·v with respect to u.
    dummies = tuple(torch.zeros_like(o, requires_grad=True) for o in outputs)
    transposed = parameters_to_vector(torch.autograd.grad(outputs, parameters, dummies, create_graph=True))

    def product(vector: torch.Tensor) -> torch.Tensor:
        jacobian_vector = torch.autograd.grad(transposed @ vector, dummies, retain_graph=True)
        weighted = tuple(m * jv for m, jv in zip(fisher, jacobian_vector))
        return parameters_to_vector(torch.autograd.grad(outputs, parameters, weighted, retain_graph=True))

    return product


def _natural_direction(parameters, gradient: torch.Tensor, distribution, old: Normal,
                       config: TRPOConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """F⁻¹ g by conjugate gradient and its curvature (F⁻¹g)ᵀ F (F⁻¹g)."""
    hessian_vector = kl_hessian_vector_product(parameters, distribution, old)

    def fisher_vector(vector: torch.Tensor) -> torch.Tensor:
        return hessian_vector(vector) + config.cg_damping * vector

    direction = conjugate_gradient(fisher_vector, gradient, config.cg_iterations)
    return direction, direction @ fisher_vector(direction)


@dataclass
class TRPOStep:
    improvement: float  # surrogate loss decrease (positive: better)
    kl: float
    step_fraction: float  # of the full trust-region step; 0: no step was accepted


def trpo_step(parameters: list[torch.nn.Parameter], surrogate: Callable[[], torch.Tensor],
              distribution: Callable[[], Normal], old: Normal, config: TRPOConfig) -> TRPOStep:
    """Update ``parameters`` in place by one TRPO step.

    ``surrogate()`` is the loss to decrease and ``distribution()`` the policy's action
    distribution on the data, both recomputed from the parameters' current values (through
    whatever inner loop they contain); ``old`` is the distribution the data was collected with,
    which ``distribution()`` equals before the step.
    """
    loss = surrogate()
    gradient = parameters_to_vector(torch.autograd.grad(loss, parameters))

    direction, curvature = _natural_direction(parameters, gradient, distribution, old, config)
    full_step = direction * torch.sqrt(2 * config.max_kl / curvature.clamp(min=1e-12))
    start = parameters_to_vector(parameters).detach()
    fraction = 1.0
    with torch.no_grad():
        for _ in range(config.line_search_steps):
            vector_to_parameters(start - fraction * full_step, parameters)
            with torch.enable_grad():  # the inner loop inside the surrogate needs its gradients
                new_loss, new_kl = surrogate().detach(), mean_kl(distribution(), old).detach()
            if new_loss < loss.detach() and new_kl <= config.max_kl:
                return TRPOStep(float(loss - new_loss), float(new_kl), fraction)
            fraction *= config.backtrack_ratio
        vector_to_parameters(start, parameters)
    return TRPOStep(0.0, 0.0, 0.0)
