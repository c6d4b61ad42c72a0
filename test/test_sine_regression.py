"""CAVIA and MAML on sine regression: the inner step, the second-order outer gradient, what each
method adapts, and the command line."""
from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from training.sine_regression import (
    AMPLITUDE, PHASE, SineTasks, adapt_to, default_sine_config, evaluate, load_model, main, make_network, train,
)


def tiny(method: str, context: int, **changes):
    config = replace(default_sine_config(method, context), hidden=(6,), **changes)
    torch.manual_seed(0)
    return make_network(config).double(), config


def task_data(tasks=3, points=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(tasks, points, 1, generator=g, dtype=torch.float64) * 10 - 5
    return x, torch.sin(x) * torch.arange(1, tasks + 1, dtype=torch.float64)[:, None, None]


def mse_per_task(model, weights, x, y, context):
    return ((model.apply(weights, x, context) - y) ** 2).mean(dim=(1, 2))


@pytest.mark.parametrize("method", ["cavia", "maml"])
def test_the_inner_step_follows_the_finite_difference_gradient_of_each_tasks_loss(method):
    model, config = tiny(method, 2, inner_lr=0.3)
    x, y = task_data()
    weights, context = adapt_to(model, config, x, y, steps=1, create_graph=False)
    weights, context = [w.detach() for w in weights], context.detach()
    start = torch.zeros(3, 2, dtype=torch.float64) if method == "cavia" else model.context_init.detach().expand(3, -1)
    shared = [w.detach() for w in model.weights()]
    eps = 1e-6
    for task in range(3):
        for i in range(2):
            bump = torch.zeros_like(start)
            bump[task, i] = eps
            slope = (mse_per_task(model, shared, x, y, start + bump) - mse_per_task(model, shared, x, y, start - bump))
            assert float(context[task, i]) == pytest.approx(float(start[task, i] - 0.3 * slope[task] / (2 * eps)),
                                                            abs=1e-7)
    if method == "maml":  # every weight moves, by each task's own gradient
        first = shared[0]
        bump = torch.zeros_like(first)
        bump[1, 0] = eps
        for task in range(3):
            up = mse_per_task(model, [first + bump, *shared[1:]], x, y, start)[task]
            down = mse_per_task(model, [first - bump, *shared[1:]], x, y, start)[task]
            expected = first[1, 0] - 0.3 * (up - down) / (2 * eps)
            assert float(weights[0][task, 1, 0]) == pytest.approx(float(expected), abs=1e-7)


def test_cavia_adapts_only_the_context():
    model, config = tiny("cavia", 3)
    before = [w.detach().clone() for w in model.weights()]
    x, y = task_data()
    weights, context = adapt_to(model, config, x, y, steps=3, create_graph=True)
    assert all(w is p for w, p in zip(weights, model.weights()))  # the shared tensors themselves
    assert all(torch.equal(w, b) for w, b in zip(model.weights(), before))
    assert context.shape == (3, 3) and bool((context != 0).all())
    assert model.context_init is None and len(list(model.parameters())) == len(before)


@pytest.mark.parametrize("method,first_order", [("cavia", False), ("maml", False), ("maml", True)])
def test_the_outer_gradient_is_the_derivative_through_the_inner_step(method, first_order):
    """Backpropagation through the inner step against a finite difference of the whole meta-loss
    (inner step included): they agree at second order and, for MAML, differ at first order."""
    model, config = tiny(method, 2, inner_lr=0.2, first_order=first_order)
    x, y = task_data()
    x_query, y_query = task_data(seed=1)

    def outer_loss():
        weights, context = adapt_to(model, config, x, y, steps=2, create_graph=not config.first_order)
        return mse_per_task(model, weights, x_query, y_query, context).mean()

    parameter = model.layers[0].weight
    gradient = torch.autograd.grad(outer_loss(), parameter)[0][2, 0]
    eps = 1e-6
    with torch.no_grad():
        parameter[2, 0] += eps
    up = outer_loss().detach()
    with torch.no_grad():
        parameter[2, 0] -= 2 * eps
    down = outer_loss().detach()
    finite_difference = (up - down) / (2 * eps)
    if first_order:
        assert abs(float(gradient - finite_difference)) > 1e-4
    else:
        assert float(gradient) == pytest.approx(float(finite_difference), rel=1e-5, abs=1e-8)


def test_batched_maml_equals_adapting_each_task_alone():
    model, config = tiny("maml", 1, inner_lr=0.1)
    x, y = task_data()
    weights, context = adapt_to(model, config, x, y, steps=2, create_graph=False)
    for task in range(3):
        alone, alone_context = adapt_to(model, config, x[task:task + 1], y[task:task + 1], steps=2, create_graph=False)
        for batched, single in zip(weights, alone):
            torch.testing.assert_close(batched[task], single[0])
        torch.testing.assert_close(context[task], alone_context[0])


def test_tasks_follow_finns_protocol():
    tasks = SineTasks.sample(20_000, torch.Generator().manual_seed(0))
    assert AMPLITUDE[0] <= float(tasks.amplitude.min()) and float(tasks.amplitude.max()) <= AMPLITUDE[1]
    assert float(tasks.amplitude.mean()) == pytest.approx(2.55, abs=0.05)
    assert PHASE[0] <= float(tasks.phase.min()) and float(tasks.phase.max()) <= math.pi
    x = torch.tensor([[[tasks.phase[0] + math.pi / 2]]])
    first = SineTasks(tasks.amplitude[:1], tasks.phase[:1])
    assert float(first(x)) == pytest.approx(float(tasks.amplitude[0]))


def test_meta_training_lowers_the_test_error_and_keeps_the_best_model(tmp_path):
    config = replace(default_sine_config("cavia", 2), iterations=200, validate_interval=50, validate_tasks=50)
    generator = torch.Generator().manual_seed(3)
    torch.manual_seed(config.seed)
    untrained = evaluate(make_network(config), config, 300, generator).summary(1)[0]
    model = train(config, tmp_path / "run", log=lambda line: None)
    trained = evaluate(model, config, 300, torch.Generator().manual_seed(3)).summary(1)[0]
    assert trained < 0.7 * untrained
    loaded, loaded_config = load_model(tmp_path / "run" / "model.safetensors")
    assert loaded_config == config
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), model.state_dict().values()))


def test_the_command_line_refuses_bad_input_in_one_line(tmp_path, capsys):
    (tmp_path / "taken").mkdir()
    for argv, message in ((["train", "--out", str(tmp_path / "taken")], "exists; choose another --out"),
                          (["train", "--method", "cavia", "--context", "0", "--out", str(tmp_path / "a")],
                           "cavia needs a context of at least 1, got 0"),
                          (["train", "--iterations", "0", "--out", str(tmp_path / "b")], "at least 1, got 0")):
        with pytest.raises(SystemExit) as stop:
            main(argv)
        assert stop.value.code == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err
    (tmp_path / "bad.safetensors").write_bytes(b"not a model")
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        load_model(tmp_path / "bad.safetensors")


def test_the_table_trains_every_row_once_and_reuses_finished_runs(tmp_path):
    from training.sine_regression import run_table

    lines = []
    table = run_table(tmp_path, iterations=20, log=lines.append, tasks=50)
    rows = table.strip().splitlines()[2:]
    assert [r.split(" | ")[0:2] for r in rows] == [["| CAVIA", c] for c in ("1", "2", "3", "4", "5", "50")] + \
        [["| MAML", c] for c in ("0", "1", "2", "3", "4", "5", "50")]
    assert all((tmp_path / name).stat().st_size > 0 for name in ("table.md", "steps.md", "sine_steps.png",
                                                                  "sine_context.png"))
    lines.clear()
    assert run_table(tmp_path, iterations=20, log=lines.append, tasks=50) == table  # nothing trained again
    assert sum("finished, reused" in line for line in lines) == 13
    with pytest.raises(ValueError, match="holds a run of other settings"):
        run_table(tmp_path, iterations=30, tasks=50)
