"""What one Fisher-vector product of TRPO's conjugate gradient costs, at the thesis's HalfCheetah
settings (40 tasks x 20 rollouts x 200 steps, 20 observations, 6 actions, 2 x 100 ReLU; CAVIA
with 50 context parameters, MAML over every weight), through the second-order inner step:

    python benchmarks/trpo_fisher.py [--threads 1] [--products 3]

- double backward: differentiating the mean KL's gradient again (what the trainer did before);
- Gauss-Newton: ``training.trpo.kl_hessian_vector_product``, what it does now.
Each is timed as the one-off graph build and the mean of ``--products`` products, on random
episodes (the cost does not depend on their values); the two products' relative difference is
printed too. An iteration takes 11 products (10 conjugate-gradient steps and the curvature).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch
from torch.nn.utils import parameters_to_vector

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fastadapt_ros.context_policy import ContextPolicy, ContextPolicyArchitecture, Episodes  # noqa: E402
from training.trpo import kl_hessian_vector_product, mean_kl  # noqa: E402

TASKS, ROLLOUTS, STEPS, OBS, ACTIONS = 40, 20, 200, 20, 6


def timed(function):
    start = time.perf_counter()
    result = function()
    return time.perf_counter() - start, result


def measure(method: str, products: int) -> None:
    torch.manual_seed(0)
    cavia = method == "cavia"
    policy = ContextPolicy(ContextPolicyArchitecture(method=method, context_size=50 if cavia else 0,
                                                     inner_lr=10.0 if cavia else 0.1, gamma=0.99), OBS, ACTIONS)

    def episodes():
        return Episodes(torch.randn(TASKS, ROLLOUTS, STEPS, OBS), torch.randn(TASKS, ROLLOUTS, STEPS, ACTIONS),
                        torch.randn(TASKS, ROLLOUTS, STEPS))

    before, obs = episodes(), episodes().obs.flatten(1, 2)

    def distribution():
        start, context = policy.start(TASKS)
        parameters, adapted = policy.adapted_parameters(before, start, context, create_graph=True)
        return policy.distribution(parameters, adapted, obs)

    current = distribution()
    old = torch.distributions.Normal(current.mean.detach(), current.scale.detach())
    parameters = list(policy.parameters())
    vectors = [torch.randn(sum(p.numel() for p in parameters)) for _ in range(products)]

    start = time.perf_counter()
    kl_gradient = parameters_to_vector(torch.autograd.grad(mean_kl(distribution(), old), parameters,
                                                           create_graph=True))
    build_double = time.perf_counter() - start
    double_s, exact = timed(lambda: [parameters_to_vector(torch.autograd.grad(kl_gradient @ v, parameters,
                                                                              retain_graph=True)) for v in vectors])
    kl_gradient = None  # its graph freed before the other is built
    build_gn, product = timed(lambda: kl_hessian_vector_product(parameters, distribution, old))
    gn_s, approx = timed(lambda: [product(v) for v in vectors])
    difference = max(float((a - e).norm() / e.norm()) for a, e in zip(approx, exact))
    print(f"{method:5s}  double backward: build {build_double:5.2f} s, product {double_s / products:5.2f} s   "
          f"Gauss-Newton: build {build_gn:5.2f} s, product {gn_s / products:5.2f} s   "
          f"speed-up per product {double_s / gn_s:4.2f}x   relative difference {difference:.1e}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--products", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), load average {os.getloadavg()[0]:.2f}")
    for method in ("cavia", "maml"):
        measure(method, args.products)


if __name__ == "__main__":
    main()
