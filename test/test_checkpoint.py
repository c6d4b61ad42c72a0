"""Self-describing checkpoints: round trip, atomic writes, refusal of unusable files."""
from __future__ import annotations

import json
import pickle
import random
import signal
import subprocess
import sys
import textwrap
import time
import zipfile

import pytest
import torch
from safetensors.torch import save, save_file

from fastadapt_ros import checkpoint as ckpt
from fastadapt_ros.checkpoint import CheckpointError, load_checkpoint, read_checkpoint_info
from fastadapt_ros.make_checkpoint import make_untrained_checkpoint


@pytest.fixture
def cheetah(tmp_path):
    return make_untrained_checkpoint("HalfCheetahDir", tmp_path / "cheetah.safetensors", seed=4)


def test_round_trip_describes_and_rebuilds_the_agent(cheetah, tmp_path):
    agent, info = load_checkpoint(cheetah)
    assert info.env_id == "HalfCheetahDir" and info.algorithm == "untrained" and info.frames == 0
    assert info.observation_space.names[0] == "qpos/rootz" and info.action_space.names[0] == "bthigh"
    assert info.architecture.encoder.gru_hidden_size == 128 and info.architecture.policy.layers == (128, 128)
    again = make_untrained_checkpoint("HalfCheetahDir", tmp_path / "same.safetensors", seed=4)
    other, _ = load_checkpoint(again)
    obs = torch.randn(2, 20)
    with torch.no_grad():
        a = agent.act(obs, agent.prior(2), True).action
        b = other.act(obs, other.prior(2), True).action
    assert torch.equal(a, b)
    assert read_checkpoint_info(cheetah) == info


def test_a_failed_write_leaves_the_previous_checkpoint(cheetah, monkeypatch):
    before = cheetah.read_bytes()
    agent, info = load_checkpoint(cheetah)

    def crash(tensors, path, metadata):
        open(path, "wb").write(b"half a file")
        raise OSError("disk full")

    monkeypatch.setattr(ckpt, "save_file", crash)
    with pytest.raises(OSError):
        ckpt.save_checkpoint(cheetah, agent, info)
    assert cheetah.read_bytes() == before
    assert [p.name for p in cheetah.parent.iterdir()] == [cheetah.name]  # no temporary left


@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty"])
def test_damaged_files_are_refused_with_a_reason(cheetah, damage):
    data = cheetah.read_bytes()
    cheetah.write_bytes({"truncated": data[: len(data) // 2], "garbage": b"\x00\xff" * 500, "empty": b""}[damage])
    with pytest.raises(CheckpointError, match="not a readable safetensors file"):
        load_checkpoint(cheetah)


class Payload:
    """Unpickling it creates ``marker``: proof that a file was unpickled."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


# How each kind of pickle is written.
PICKLES = {
    **{f"protocol-{n}": (lambda obj, path, n=n: path.write_bytes(pickle.dumps(obj, protocol=n))) for n in (2, 3, 4, 5)},
    "torch.save": torch.save,
    "torch.save-legacy": lambda obj, path: torch.save(obj, path, _use_new_zipfile_serialization=False),
}


@pytest.mark.parametrize("suffix", [".pt", ".safetensors"])
@pytest.mark.parametrize("kind", PICKLES)
def test_a_pickle_is_named_and_refused_without_running_it(tmp_path, kind, suffix):
    marker = tmp_path / "pwned"
    evil = tmp_path / f"evil{suffix}"
    PICKLES[kind]({"weights": Payload(marker)}, evil)
    with pytest.raises(CheckpointError) as refused:
        load_checkpoint(evil)
    message = str(refused.value)
    assert message.startswith(f"{evil}: a ") and "pickle" in message and "can run any code" in message
    assert ("zip archive holding a pickle" in message) == (kind == "torch.save"), message
    assert not marker.exists()
    # The file does carry a live payload (shown without unpickling anything): its call is in the
    # file (torch.save stores its pickle uncompressed), and making that call creates the marker.
    assert str(marker).encode() in evil.read_bytes()
    call, args = Payload(marker).__reduce__()
    call(*args).close()
    assert marker.exists()


def test_a_safetensors_header_that_starts_like_a_pickle_is_read_as_safetensors(tmp_path):
    # A 640-byte header's length starts b"\x80\x02", a protocol 2 pickle's first bytes.
    path = tmp_path / "odd.safetensors"
    for pad in range(700):
        path.write_bytes(save({"x": torch.zeros(1)}, metadata={"pad": "x" * pad}))
        if path.read_bytes()[:2] == b"\x80\x02":
            break
    else:
        pytest.fail("no header of 640 bytes")
    with pytest.raises(CheckpointError, match=f"safetensors file without a '{ckpt.METADATA_KEY}' header"):
        load_checkpoint(path)


def test_a_zip_without_a_pickle_is_not_called_one(tmp_path):
    path = tmp_path / "weights.zip"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("notes.txt", "no pickle here")
    with pytest.raises(CheckpointError, match="not a readable safetensors file"):
        load_checkpoint(path)


@pytest.mark.parametrize("case", ["empty", "directory", "missing"])
def test_an_unusable_path_says_why(tmp_path, case):
    path, reason = {
        "empty": ("", "no checkpoint path given"),
        "directory": (str(tmp_path), f"{tmp_path}: is a directory, not a checkpoint file"),
        "missing": (str(tmp_path / "nope.safetensors"), f"{tmp_path / 'nope.safetensors'}: no such checkpoint file"),
    }[case]
    with pytest.raises(CheckpointError) as refused:
        load_checkpoint(path)
    assert str(refused.value) == reason


def test_headers_and_weights_are_checked(cheetah, tmp_path):
    agent, info = load_checkpoint(cheetah)
    tensors = {k: v.contiguous() for k, v in agent.state_dict().items()}
    cases = {
        "no_header": (tensors, {}),
        "future": (tensors, {ckpt.METADATA_KEY: json.dumps({**info.to_dict(), "format_version": 99})}),
        "other_format": (tensors, {ckpt.METADATA_KEY: json.dumps({"format": "something else"})}),
        "bad_json": (tensors, {ckpt.METADATA_KEY: "{not json"}),
        "missing_weight": ({k: v for k, v in tensors.items() if "gru" not in k},
                           {ckpt.METADATA_KEY: json.dumps(info.to_dict())}),
        "nan_weight": ({**tensors, "policy.value_head.bias": torch.tensor([float("nan")])},
                       {ckpt.METADATA_KEY: json.dumps(info.to_dict())}),
    }
    reasons = {"no_header": "header", "future": "version 99", "other_format": "not a fastadapt_ros.agent",
               "bad_json": "malformed", "missing_weight": "do not match", "nan_weight": "NaN"}
    for name, (t, metadata) in cases.items():
        path = tmp_path / f"{name}.safetensors"
        save_file(t, str(path), metadata=metadata)
        with pytest.raises(CheckpointError, match=reasons[name]):
            load_checkpoint(path)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "absent.safetensors")


@pytest.mark.parametrize("env_id", ["Gridworld", "SparsePointRobot", "HalfCheetahVel", "AntDir", "AntGoal"])
def test_the_command_writes_a_loadable_checkpoint_for_every_env(tmp_path, env_id, capsys):
    from fastadapt_ros.make_checkpoint import main
    from sim_bridge.registry import make_env

    main(["--env", env_id, "--out", str(tmp_path / "agent.safetensors")])
    assert capsys.readouterr().out.strip() == str(tmp_path / "agent.safetensors")
    agent, info = load_checkpoint(tmp_path / "agent.safetensors")
    env = make_env(env_id)
    assert info.env_id == env_id
    assert info.observation_space == env.observation_spec and info.action_space == env.action_spec
    with torch.no_grad():
        out = agent.act(torch.zeros(1, env.observation_spec.size), agent.prior(1), deterministic=True)
    assert out.action.shape[0] == 1


def test_the_command_writes_a_pearl_agent_the_evaluators_and_the_node_load(tmp_path, capsys):
    from fastadapt_ros.checkpoint import load_deployable, load_pearl_agent
    from fastadapt_ros.make_checkpoint import main
    from fastadapt_ros.pearl import PearlAgent

    main(["--env", "SparsePointRobot", "--algorithm", "pearl", "--out", str(tmp_path / "pearl.safetensors")])
    agent, info = load_pearl_agent(tmp_path / "pearl.safetensors")
    assert isinstance(agent, PearlAgent) and info.algorithm == "pearl" and info.env_id == "SparsePointRobot"
    assert info.extra["untrained"] and info.extra["episodes_per_task"] == info.training_config["eval_episodes"]
    assert isinstance(load_deployable(tmp_path / "pearl.safetensors")[0], PearlAgent)
    with pytest.raises(CheckpointError, match="PEARL checkpoint"):
        load_checkpoint(tmp_path / "pearl.safetensors")


def test_a_write_clears_what_a_killed_write_of_the_same_file_left(cheetah):
    agent, info = load_checkpoint(cheetah)
    # What SIGKILL mid-write leaves: the old-style temporary file and a scratch directory
    # holding safetensors' own half-written temporary.
    left_file = cheetah.parent / f".{cheetah.name}.k1ll3d.tmp"
    left_dir = cheetah.parent / f".{cheetah.name}.d34dd1r.tmp"
    left_file.write_bytes(b"half")
    left_dir.mkdir()
    (left_dir / ".tmpAbC123").write_bytes(b"half")
    unrelated = cheetah.parent / ".other.safetensors.x.tmp"
    unrelated.write_bytes(b"not ours")

    ckpt.save_checkpoint(cheetah, agent, info)
    assert sorted(p.name for p in cheetah.parent.iterdir()) == sorted([cheetah.name, unrelated.name])
    assert read_checkpoint_info(cheetah) == info
    assert oct(cheetah.stat().st_mode & 0o777) == oct(0o644)


def test_the_architecture_round_trip_keeps_vae_normalised_states(cheetah, tmp_path):
    from dataclasses import replace

    from fastadapt_ros.agent import Agent

    agent, info = load_checkpoint(cheetah)
    older = {k: v for k, v in info.architecture.to_dict().items() if k != "vae_normalised_states"}
    assert type(info.architecture).from_dict(older) == info.architecture  # written before the field: raw
    arch = replace(info.architecture, vae_normalised_states=True)
    normalised = Agent(arch, info.observation_space, info.action_space)
    normalised.load_state_dict(agent.state_dict())
    with torch.no_grad():
        normalised.obs_normaliser.update(torch.randn(100, 20) * 4 + 1)
    path = ckpt.save_checkpoint(tmp_path / "normalised.safetensors", normalised, replace(info, architecture=arch))
    loaded, loaded_info = load_checkpoint(path)
    assert loaded_info.architecture.vae_normalised_states is True
    obs, action, reward = torch.randn(2, 20), torch.rand(2, 6), torch.randn(2)
    with torch.no_grad():
        expected = normalised.update_belief(normalised.prior(2), action, reward, obs).mean
        torch.testing.assert_close(loaded.update_belief(loaded.prior(2), action, reward, obs).mean, expected)
        assert not torch.allclose(agent.update_belief(agent.prior(2), action, reward, obs).mean, expected)


def _round_trip_with_policy_option(cheetah, tmp_path, option, action_space=None):
    """The shipped cheetah agent's architecture read as if written before ``option`` existed (it
    must read as off), then an agent with it on saved and loaded: (that agent, the loaded one, its info)."""
    from dataclasses import replace

    from fastadapt_ros.agent import Agent

    _, info = load_checkpoint(cheetah)
    older = info.architecture.to_dict()
    older["policy"] = {k: v for k, v in older["policy"].items() if k != option}
    assert type(info.architecture).from_dict(older) == info.architecture
    arch = replace(info.architecture, policy=replace(info.architecture.policy, **{option: True}))
    info = replace(info, architecture=arch, action_space=action_space or info.action_space)
    agent = Agent(arch, info.observation_space, info.action_space)
    loaded, loaded_info = load_checkpoint(ckpt.save_checkpoint(tmp_path / f"{option}.safetensors", agent, info))
    assert getattr(loaded_info.architecture.policy, option) is True
    return agent, loaded, loaded_info


def test_the_architecture_round_trip_keeps_the_separate_critic(cheetah, tmp_path):
    separate, loaded, info = _round_trip_with_policy_option(cheetah, tmp_path, "separate_critic")
    obs, features = torch.randn(3, 20), torch.randn(3, info.architecture.policy_condition_size)
    with torch.no_grad():
        (expected_dist, expected_value), (dist, value) = separate.policy(obs, features), loaded.policy(obs, features)
    torch.testing.assert_close(dist.mean, expected_dist.mean)
    torch.testing.assert_close(value, expected_value)


def test_the_architecture_round_trip_keeps_normalised_actions(cheetah, tmp_path):
    from fastadapt_ros.spaces import SpaceSpec

    half_box = SpaceSpec.box(load_checkpoint(cheetah)[1].action_space.names, -0.5, 0.5)
    _, loaded, _ = _round_trip_with_policy_option(cheetah, tmp_path, "normalised_actions", half_box)
    torch.testing.assert_close(loaded.applied_action(torch.full((1, 6), 0.8)), torch.full((1, 6), 0.4))


def test_ctrl_c_during_a_load_is_an_interrupt_not_a_damaged_file(cheetah):
    # Native code between the file and the tensors can swallow the KeyboardInterrupt and fail with an
    # unrelated error, which would read as damage. A child loads in a loop; each Ctrl-C must come out as one.
    child = textwrap.dedent("""
        import sys
        from fastadapt_ros.checkpoint import CheckpointError, load_checkpoint
        print("loading", flush=True)
        for _ in range(int(sys.argv[2])):
            try:
                while True:
                    load_checkpoint(sys.argv[1])
            except KeyboardInterrupt:
                print("interrupted", flush=True)
            except CheckpointError as error:
                print(error, flush=True)
        """)
    signals = 60
    process = subprocess.Popen([sys.executable, "-c", child, str(cheetah), str(signals)], stdout=subprocess.PIPE,
                               text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        assert process.stdout.readline() == "loading\n"
        outcomes = []
        for _ in range(signals):
            # Not a wait for anything: a random delay lands each signal somewhere else in the load loop.
            time.sleep(random.uniform(0.01, 0.05))
            process.send_signal(signal.SIGINT)
            outcomes.append(process.stdout.readline().strip())
        process.wait(timeout=30)
    finally:
        process.kill()
    assert outcomes == ["interrupted"] * signals
