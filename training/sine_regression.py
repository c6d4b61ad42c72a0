"""Few-shot sine-curve regression with CAVIA and MAML (thesis section 5.2.3, table 5.1).

    python -m training.sine_regression train --method cavia --context 5 --out runs/sine-cavia-5
    python -m training.sine_regression table --out docs/results/sine      # table 5.1, figures 5.3 and 5.4a

A task is y = A sin(x - φ) with A ~ U[0.1, 5.0] and φ ~ U[0, π]; ten shots with x ~ U[-5, 5] adapt
the model, which is then scored on 100 evenly spaced points of [-5, 5]. The thesis's text prints
A ~ U[0.1, 0.5], but its figures come from the protocol of Finn et al. (2017) that it follows,
whose code (and the thesis's own) draws A from [0.1, 5.0]: under [0.1, 0.5] a model that always
predicts 0 would already score an MSE of about 0.04, five times below table 5.1's best 0.19,
so the table's numbers only hold under [0.1, 5.0].

Both methods feed the input x together with ``context`` extra inputs to a 2 x 40 ReLU network.
CAVIA starts the context at 0 for every task and adapts only it in the inner loop; the network is
learned in the outer loop. MAML (with ``context`` > 0: Finn et al.'s extra input biases) adapts
every weight and the extra inputs in the inner loop, and learns their starting values in the
outer loop. The outer loss is the adapted model's error on ten further points of each task,
differentiated through the inner step (second order unless ``first_order``).
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import save_file

from fastadapt_ros.checkpoint import read_safetensors
from fastadapt_ros.gradient_adaptation import METHODS, ContextNetwork, adapt

AMPLITUDE = (0.1, 5.0)
PHASE = (0.0, math.pi)
INPUT_RANGE = (-5.0, 5.0)


@dataclass(frozen=True)
class SineConfig:
    method: str = "cavia"
    #: CAVIA's context parameters; MAML's extra input biases (0: plain MAML).
    context: int = 5
    hidden: tuple[int, ...] = (40, 40)
    #: Inner-loop step size: 1.0 for CAVIA (the thesis's code), 0.01 for MAML (Finn et al.'s; the
    #: 0.1 the thesis's code suggests diverges from the second step and scores 0.67 at 0 inputs).
    inner_lr: float = 1.0
    inner_steps: int = 1
    outer_lr: float = 1e-3
    tasks_per_batch: int = 25
    #: Points that adapt the model (k_meta_train), and further points the outer loss scores it on.
    shots: int = 10
    query_points: int = 10
    iterations: int = 50_000
    first_order: bool = False
    #: Iterations between validations on fresh tasks; the best validated model is the one kept.
    validate_interval: int = 1000
    validate_tasks: int = 200
    seed: int = 0


def default_sine_config(method: str, context: int) -> SineConfig:
    make_network(SineConfig(method=method, context=context))  # refuses a method or context size it cannot take
    return SineConfig(method=method, context=context, inner_lr=1.0 if method == "cavia" else 0.01)


@dataclass
class SineTasks:
    """A batch of sine tasks: amplitudes and phases [B]."""

    amplitude: torch.Tensor
    phase: torch.Tensor

    @classmethod
    def sample(cls, count: int, generator: torch.Generator) -> "SineTasks":
        def uniform(low, high):
            return low + (high - low) * torch.rand(count, generator=generator)

        return cls(uniform(*AMPLITUDE), uniform(*PHASE))

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """Targets for inputs x [B, K, 1]."""
        return self.amplitude[:, None, None] * torch.sin(x - self.phase[:, None, None])

    def sample_inputs(self, points: int, generator: torch.Generator) -> torch.Tensor:
        low, high = INPUT_RANGE
        return low + (high - low) * torch.rand(len(self.amplitude), points, 1, generator=generator)

    def evenly_spaced_inputs(self, points: int = 100) -> torch.Tensor:
        return torch.linspace(*INPUT_RANGE, points).expand(len(self.amplitude), points)[..., None]


def make_network(config: SineConfig) -> ContextNetwork:
    return ContextNetwork(config.method, 1, config.context, config.hidden, 1)


def adapt_to(network: ContextNetwork, config: SineConfig, x: torch.Tensor, y: torch.Tensor, steps: int,
             create_graph: bool) -> tuple[list[torch.Tensor], torch.Tensor]:
    """The inner loop on each task's MSE over its shots (x, y) [B, K, 1]."""
    def task_losses(weights, context):
        return ((network.apply(weights, x, context) - y) ** 2).mean(dim=(1, 2))

    weights, context = network.start(x.shape[0], x.dtype)
    return adapt(task_losses, weights, context, config.inner_lr, steps, adapt_weights=config.method == "maml",
                 create_graph=create_graph)


def meta_loss(model: ContextNetwork, config: SineConfig, tasks: SineTasks, generator: torch.Generator) -> torch.Tensor:
    """The adapted models' mean error on query points of the tasks they adapted to."""
    x_shots = tasks.sample_inputs(config.shots, generator)
    x_query = tasks.sample_inputs(config.query_points, generator)
    weights, context = adapt_to(model, config, x_shots, tasks(x_shots), config.inner_steps,
                                create_graph=not config.first_order)
    return ((model.apply(weights, x_query, context) - tasks(x_query)) ** 2).mean()


@dataclass
class Evaluation:
    """Test MSE per task [N] after each number of inner steps, and the contexts after the last."""

    mse: dict[int, torch.Tensor]
    context: torch.Tensor
    tasks: SineTasks

    def summary(self, steps: int) -> tuple[float, float]:
        """Mean MSE over the tasks and its 95% confidence half-width."""
        values = self.mse[steps]
        return float(values.mean()), float(1.96 * values.std() / math.sqrt(len(values)))


def evaluate(model: ContextNetwork, config: SineConfig, tasks: int, generator: torch.Generator,
             max_steps: int | None = None) -> Evaluation:
    """Adapt on ``shots`` points of each of ``tasks`` new tasks and score on 100 evenly spaced
    points, after 1..max_steps inner steps (default: the trained number)."""
    max_steps = max_steps or config.inner_steps
    batch = SineTasks.sample(tasks, generator)
    x = batch.sample_inputs(config.shots, generator)
    y = batch(x)
    x_test = batch.evenly_spaced_inputs()
    mse = {}
    for steps in range(1, max_steps + 1):
        weights, context = adapt_to(model, config, x, y, steps, create_graph=False)
        with torch.no_grad():
            mse[steps] = ((model.apply(weights, x_test, context) - batch(x_test)) ** 2).mean(dim=(1, 2))
    return Evaluation(mse, context.detach(), batch)


MODEL_FILE = "model.safetensors"


def save_model(model: ContextNetwork, config: SineConfig, path: Path, iteration: int) -> None:
    """The weights with the config that builds them (safetensors: nothing to unpickle)."""
    save_file(model.state_dict(), str(path), metadata={"sine_config": json.dumps(asdict(config)),
                                                       "iteration": str(iteration)})


def load_model(path: Path) -> tuple[ContextNetwork, SineConfig]:
    try:
        metadata, state = read_safetensors(path)
    except (OSError, SafetensorError) as error:
        raise ValueError(f"{path}: not a readable safetensors file ({error})") from None
    if "sine_config" not in metadata:
        raise ValueError(f"{path}: not a sine-regression model (no sine_config in its metadata)")
    data = json.loads(metadata["sine_config"])
    config = SineConfig(**{**data, "hidden": tuple(data["hidden"])})
    model = make_network(config)
    model.load_state_dict(state)
    return model, config


def train(config: SineConfig, out: Path, log=print) -> ContextNetwork:
    """Meta-train into ``out`` (config.json, progress.csv, the model that validated best, which is
    the one kept, as in the thesis's code)."""
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    validation = torch.Generator().manual_seed(10_000 + config.seed)
    model = make_network(config)
    optimiser = torch.optim.Adam(model.parameters(), lr=config.outer_lr)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(asdict(config), indent=2) + "\n")
    best, start = math.inf, time.monotonic()
    with open(out / "progress.csv", "w") as progress:
        progress.write("iteration,train_mse,validation_mse,seconds\n")
        for iteration in range(1, config.iterations + 1):
            loss = meta_loss(model, config, SineTasks.sample(config.tasks_per_batch, generator), generator)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            if iteration % config.validate_interval == 0 or iteration == config.iterations:
                mse, _ = evaluate(model, config, config.validate_tasks, validation).summary(config.inner_steps)
                seconds = time.monotonic() - start
                progress.write(f"{iteration},{loss.item():.5f},{mse:.5f},{seconds:.1f}\n")
                progress.flush()
                if mse < best:
                    best = mse
                    save_model(model, config, out / MODEL_FILE, iteration)
                log(f"{config.method} context {config.context}: iteration {iteration:,}/{config.iterations:,}  "
                    f"validation MSE {mse:.3f} (best {best:.3f})  {seconds:.0f} s")
    return load_model(out / MODEL_FILE)[0]


#: Table 5.1's rows: the context sizes (MAML: extra input biases) and the thesis's MSE for each.
THESIS_TABLE = {"cavia": {1: 0.84, 2: 0.21, 3: 0.20, 4: 0.19, 5: 0.19, 50: 0.19},
                "maml": {0: 0.33, 1: 0.29, 2: 0.24, 3: 0.24, 4: 0.23, 5: 0.23, 50: 0.23}}
TEST_TASKS, TEST_SEED = 1000, 12345


def run_table(out: Path, iterations: int, log=print, tasks: int = TEST_TASKS) -> str:
    """Train (or reuse the finished runs under ``out/runs``) every row of table 5.1, evaluate each
    on the same 1000 new tasks, and write ``table.md`` and the figures; returns the table."""
    lines = [f"| method | extra inputs | MSE (95% CI), {tasks} new tasks | thesis | iterations | train time |",
             "| --- | --- | --- | --- | --- | --- |"]
    curves = {}
    for method, rows in THESIS_TABLE.items():
        for context, thesis in rows.items():
            run_dir = out / "runs" / f"{method}-{context}"
            config = replace(default_sine_config(method, context), iterations=iterations)
            model = _finished_run(run_dir, config, log) or train(config, run_dir, log)
            evaluation = evaluate(model, config, tasks, torch.Generator().manual_seed(TEST_SEED), max_steps=10)
            mean, half_width = evaluation.summary(1)
            seconds = float(_last_row(run_dir)["seconds"])
            lines.append(f"| {method.upper() if method == 'maml' else 'CAVIA'} | {context} | {mean:.3f} ± "
                         f"{half_width:.3f} | {thesis:.2f} | {iterations:,} | {seconds / 60:.1f} min |")
            curves[(method, context)] = evaluation
    table = "\n".join(lines) + "\n"
    (out / "table.md").write_text(table)
    model, config = load_model(out / "runs" / "cavia-2" / MODEL_FILE)
    # Figure 5.3: the 2-d context after 5 inner steps on each new task.
    context = evaluate(model, replace(config, inner_steps=5), tasks, torch.Generator().manual_seed(TEST_SEED))
    write_figures({m: curves[(m, 5)] for m in METHODS}, context, out)
    steps = ["| extra inputs 5 | " + " | ".join(str(k) for k in range(1, 11)) + " |", "| --- " * 11 + "|"]
    for method in METHODS:
        means = (f"{curves[(method, 5)].summary(k)[0]:.3g}" for k in range(1, 11))
        steps.append(f"| {'CAVIA' if method == 'cavia' else 'MAML'} | " + " | ".join(means) + " |")
    (out / "steps.md").write_text("\n".join(steps) + "\n")
    return table


def write_figures(by_method: dict[str, Evaluation], context_2d: Evaluation, out: Path) -> None:
    """Figure 5.4a (test MSE over inner steps, context 5) and 5.3 (the 2-d context against the
    task's amplitude and phase)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    for method, evaluation in by_method.items():
        steps = sorted(evaluation.mse)
        means, widths = zip(*(evaluation.summary(k) for k in steps))
        ax.errorbar(steps, means, yerr=widths, label=f"{'CAVIA' if method == 'cavia' else 'MAML'} (5 extra inputs)",
                    marker="o", capsize=3)
    # Log scale: a step size that diverges after a few steps would hide the rest on a linear one.
    ax.set(xlabel="gradient steps at test time", ylabel="test MSE", xticks=steps, yscale="log")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "sine_steps.png", dpi=120)
    plt.close(fig)
    fig, axes = plt.subplots(1, 2, figsize=(9, 4))
    xi = context_2d.context.numpy()
    for ax, values, name in zip(axes, (context_2d.tasks.amplitude, context_2d.tasks.phase), ("amplitude", "phase")):
        dots = ax.scatter(xi[:, 0], xi[:, 1], c=values.numpy(), s=6, cmap="viridis")
        fig.colorbar(dots, ax=ax, label=name)
        ax.set(xlabel="context 1", ylabel="context 2", title=f"coloured by {name}")
    fig.tight_layout()
    fig.savefig(out / "sine_context.png", dpi=120)
    plt.close(fig)


def _last_row(run_dir: Path) -> dict[str, str]:
    return list(csv.DictReader(open(run_dir / "progress.csv")))[-1]


def _finished_run(run_dir: Path, config: SineConfig, log) -> ContextNetwork | None:
    """The model of a finished run of ``config`` in ``run_dir``; None where there is none.

    A run of other settings there is refused rather than overwritten or mixed into the table.
    """
    if not (run_dir / "config.json").exists():
        return None
    found = json.loads((run_dir / "config.json").read_text())
    if found != json.loads(json.dumps(asdict(config))):
        raise ValueError(f"{run_dir} holds a run of other settings; move it away or choose another --out")
    if not (run_dir / MODEL_FILE).exists() or int(_last_row(run_dir)["iteration"]) < config.iterations:
        raise ValueError(f"{run_dir} holds an unfinished run; delete it to train that row again")
    log(f"{run_dir}: finished, reused")
    return load_model(run_dir / MODEL_FILE)[0]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m training.sine_regression", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    one = commands.add_parser("train", help="meta-train one model")
    one.add_argument("--method", choices=METHODS, default="cavia")
    one.add_argument("--context", type=int, default=5, help="CAVIA's context size, MAML's extra input biases")
    one.add_argument("--iterations", type=int, default=SineConfig.iterations)
    one.add_argument("--seed", type=int, default=0)
    one.add_argument("--out", type=Path, required=True)
    table = commands.add_parser("table", help="table 5.1 and figures 5.3 and 5.4a")
    table.add_argument("--iterations", type=int, default=SineConfig.iterations)
    table.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    if args.iterations < 1:
        parser.error(f"--iterations must be at least 1, got {args.iterations}")
    torch.set_num_threads(1)
    try:
        if args.command == "train":
            if args.out.exists():
                parser.error(f"{args.out} exists; choose another --out (nothing is overwritten)")
            config = replace(default_sine_config(args.method, args.context), iterations=args.iterations,
                             seed=args.seed)
            model = train(config, args.out)
            mean, half_width = evaluate(model, config, TEST_TASKS,
                                        torch.Generator().manual_seed(TEST_SEED)).summary(config.inner_steps)
            print(f"test MSE on {TEST_TASKS} new tasks: {mean:.3f} ± {half_width:.3f}")
        else:
            print(run_table(args.out, args.iterations), end="")
    except ValueError as error:
        parser.error(str(error))


if __name__ == "__main__":
    main()
