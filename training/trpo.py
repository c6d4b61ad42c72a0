"""Trust-region policy optimisation's update (Schulman et al., 2015), for any differentiable
surrogate loss and mean KL: the outer loop of CAVIA and MAML in RL (thesis section 5.3).

The step direction solves F x = g by conjugate gradient, where F is the Hessian of the mean KL
(the Fisher information) applied to vectors by double backpropagation and g the surrogate's
gradient; it is scaled to the trust region's edge and shrunk by a backtracking line search until
the surrogate improves and the KL stays within ``max_kl``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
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


def _natural_direction(parameters, gradient: torch.Tensor, kl, config: TRPOConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """F⁻¹ g by conjugate gradient and its curvature (F⁻¹g)ᵀ F (F⁻¹g), F the KL's Hessian."""
    # The KL's gradient as a function of the parameters, built once: each Fisher-vector product
    # is then one backward pass through it (the graph is kept for the next, and freed on return).
    kl_gradient = parameters_to_vector(torch.autograd.grad(kl(), parameters, create_graph=True))

    def fisher_vector(vector: torch.Tensor) -> torch.Tensor:
        product = parameters_to_vector(torch.autograd.grad(kl_gradient @ vector, parameters, retain_graph=True))
        return product + config.cg_damping * vector

    direction = conjugate_gradient(fisher_vector, gradient, config.cg_iterations)
    return direction, direction @ fisher_vector(direction)


@dataclass
class TRPOStep:
    improvement: float  # surrogate loss decrease (positive: better)
    kl: float
    step_fraction: float  # of the full trust-region step; 0: no step was accepted


def trpo_step(parameters: list[torch.nn.Parameter], surrogate: Callable[[], torch.Tensor],
              kl: Callable[[], torch.Tensor], config: TRPOConfig) -> TRPOStep:
    """Update ``parameters`` in place by one TRPO step.

    ``surrogate()`` is the loss to decrease and ``kl()`` the mean KL from the policy the data was
    collected with; both are recomputed from the parameters' current values (through whatever
    inner loop they contain).
    """
    loss = surrogate()
    gradient = parameters_to_vector(torch.autograd.grad(loss, parameters))

    direction, curvature = _natural_direction(parameters, gradient, kl, config)
    full_step = direction * torch.sqrt(2 * config.max_kl / curvature.clamp(min=1e-12))
    start = parameters_to_vector(parameters).detach()
    fraction = 1.0
    with torch.no_grad():
        for _ in range(config.line_search_steps):
            vector_to_parameters(start - fraction * full_step, parameters)
            with torch.enable_grad():  # the inner loop inside the surrogate needs its gradients
                new_loss, new_kl = surrogate().detach(), kl().detach()
            if new_loss < loss.detach() and new_kl <= config.max_kl:
                return TRPOStep(float(loss - new_loss), float(new_kl), fraction)
            fraction *= config.backtrack_ratio
        vector_to_parameters(start, parameters)
    return TRPOStep(0.0, 0.0, 0.0)
