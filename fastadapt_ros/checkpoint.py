"""Self-describing agent checkpoints in safetensors format.

A checkpoint is one ``.safetensors`` file: the agent's tensors (weights and normaliser
statistics) and a JSON header under the metadata key ``fastadapt_ros`` with everything needed
to rebuild and check the agent: format version, env id, algorithm, architecture, observation and
action spaces (names and bounds), training config and frame count. safetensors holds only
tensors and strings, so loading never executes code from the file; a pickle (what ``torch.save``
writes) is told from its first bytes and refused, named as one, without being unpickled.
"""
from __future__ import annotations

import glob
import json
import os
import shutil
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from torch import nn

from fastadapt_ros.agent import Agent
from fastadapt_ros.architecture import AgentArchitecture
from fastadapt_ros.context_policy import ContextPolicy, ContextPolicyArchitecture
from fastadapt_ros.gradient_adaptation import METHODS as GRADIENT_METHODS
from fastadapt_ros.pearl import PearlAgent, PearlArchitecture
from fastadapt_ros.spaces import SpaceSpec

FORMAT = "fastadapt_ros.agent"
FORMAT_VERSION = 1
METADATA_KEY = "fastadapt_ros"


class CheckpointError(Exception):
    """A checkpoint that cannot be used; the message says why."""


@dataclass(frozen=True)
class CheckpointInfo:
    env_id: str
    algorithm: str
    #: A belief agent's (variBAD and the others), for CAVIA and MAML a context policy's, or PEARL's.
    architecture: AgentArchitecture | ContextPolicyArchitecture | PearlArchitecture
    observation_space: SpaceSpec
    action_space: SpaceSpec
    frames: int = 0
    training_config: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "env_id": self.env_id,
            "algorithm": self.algorithm,
            "architecture": self.architecture.to_dict(),
            "observation_space": self.observation_space.to_dict(),
            "action_space": self.action_space.to_dict(),
            "frames": self.frames,
            "training_config": self.training_config,
            "extra": self.extra,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "CheckpointInfo":
        if data.get("format") != FORMAT:
            raise CheckpointError(f"not a {FORMAT} checkpoint (format {data.get('format')!r})")
        if data.get("format_version") != FORMAT_VERSION:
            raise CheckpointError(
                f"checkpoint format version {data.get('format_version')} is not supported "
                f"(this build reads version {FORMAT_VERSION})"
            )
        architecture = (ContextPolicyArchitecture if data["algorithm"] in GRADIENT_METHODS
                        else PearlArchitecture if data["algorithm"] == "pearl" else AgentArchitecture)
        return cls(data["env_id"], data["algorithm"], architecture.from_dict(data["architecture"]),
                   SpaceSpec.from_dict(data["observation_space"]), SpaceSpec.from_dict(data["action_space"]),
                   int(data["frames"]), data["training_config"], data.get("extra", {}))


def save_checkpoint(path, agent: nn.Module, info: CheckpointInfo) -> Path:
    """Write atomically: a crash mid-write leaves the previous file at ``path`` intact."""
    tensors = {k: v.detach().contiguous().cpu() for k, v in agent.state_dict().items()}
    return write_safetensors_atomically(path, tensors, {METADATA_KEY: json.dumps(info.to_dict())})


def write_safetensors_atomically(path, tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> Path:
    """Write a safetensors file so that ``path`` holds either the old or the whole new file.

    The file is written inside a private directory next to ``path`` (safetensors puts its own
    temporary there too) and renamed into place. A process killed mid-write cannot clean up, so
    each write first removes what earlier killed writes of the same file left: a training run
    killed and resumed many times must not fill the disk with half-written gigabyte states.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for stale in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        if stale.is_dir():
            shutil.rmtree(stale, ignore_errors=True)
        else:
            stale.unlink(missing_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        tmp = scratch / path.name
        save_file(tensors, tmp, metadata=metadata)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # temporaries are private; a checkpoint is meant to be shared
        os.replace(tmp, path)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return path


def read_safetensors(path, with_tensors: bool = True) -> tuple[dict[str, str], dict[str, torch.Tensor] | None]:
    """A safetensors file's metadata and (optionally) its tensors; safetensors' own errors for a damaged file.

    It reads through NumPy: safetensors' torch path calls torch from native code that swallows a
    KeyboardInterrupt and fails with an unrelated error, so a Ctrl-C mid-load would read as damage.
    """
    with safe_open(str(path), framework="numpy") as f:
        metadata = f.metadata() or {}
        tensors = {k: torch.from_numpy(f.get_tensor(k)) for k in f.keys()} if with_tensors else None
    return metadata, tensors


def read_checkpoint_info(path) -> CheckpointInfo:
    return _open(path)[1]


def load_checkpoint(path) -> tuple[Agent, CheckpointInfo]:
    """Rebuild a belief agent from a checkpoint; raise CheckpointError with the reason if unusable."""
    tensors, info = _open(path, with_tensors=True)
    if info.algorithm in GRADIENT_METHODS:
        raise CheckpointError(f"{path}: a {info.algorithm} checkpoint, which adapts by gradient steps rather "
                              "than a belief (load_context_policy reads it)")
    if info.algorithm == "pearl":
        raise CheckpointError(f"{path}: a PEARL checkpoint, which samples its task variable from a posterior "
                              "rather than keeping a belief (load_pearl_agent reads it)")
    return _build(path, lambda: Agent(info.architecture, info.observation_space, info.action_space), tensors), info


def load_context_policy(path) -> tuple[ContextPolicy, CheckpointInfo]:
    """Rebuild a CAVIA or MAML policy from a checkpoint; raise CheckpointError if unusable."""
    tensors, info = _open(path, with_tensors=True)
    if info.algorithm not in GRADIENT_METHODS:
        raise CheckpointError(f"{path}: a {info.algorithm} checkpoint, not CAVIA's or MAML's")
    if info.action_space.is_discrete:
        raise CheckpointError(f"{path}: a {info.algorithm} checkpoint for discrete actions, which its Gaussian "
                              "policy cannot take")
    return _build(path, lambda: ContextPolicy(info.architecture, info.observation_space.size,
                                              info.action_space.network_size), tensors), info


def load_pearl_agent(path) -> tuple[PearlAgent, CheckpointInfo]:
    """Rebuild a PEARL agent (encoder and policy) from a checkpoint; raise CheckpointError if unusable."""
    tensors, info = _open(path, with_tensors=True)
    if info.algorithm != "pearl":
        raise CheckpointError(f"{path}: a {info.algorithm} checkpoint, not PEARL's")
    return _build(path, lambda: PearlAgent(info.architecture, info.observation_space, info.action_space),
                  tensors), info


def _build(path, make: Callable[[], nn.Module], tensors: dict[str, torch.Tensor]):
    """The module ``make`` builds, with ``tensors`` as its weights."""
    try:
        module = make()
        module.load_state_dict(tensors, strict=True)
    except (RuntimeError, ValueError, TypeError, KeyError) as e:
        raise CheckpointError(f"{path}: weights do not match the described architecture: {e}") from e
    for name, value in module.state_dict().items():
        if value.is_floating_point() and not torch.isfinite(value).all():
            raise CheckpointError(f"{path}: tensor {name} holds NaN or infinite values")
    return module.eval()


def load_deployable(path) -> tuple[Agent | ContextPolicy | PearlAgent, CheckpointInfo]:
    """The agent of a checkpoint that acts on its own observations: a belief agent but not an
    oracle, a CAVIA or MAML policy, or a PEARL agent."""
    algorithm = read_checkpoint_info(path).algorithm
    if algorithm in GRADIENT_METHODS:
        return load_context_policy(path)
    if algorithm == "pearl":
        return load_pearl_agent(path)
    agent, info = load_checkpoint(path)
    if agent.is_oracle:
        raise CheckpointError(f"{path}: a multi-task oracle acts on the true task, which a deployed "
                              "agent never sees; it is for evaluation only")
    return agent, info


def _pickle_kind(path: Path) -> str | None:
    """Which kind of pickle the file is, told from its first bytes alone (nothing is unpickled).

    A safetensors file starts with its header's length (8 bytes, little-endian) and then "{":
    a 640-byte header also starts 0x80 0x02, like a protocol 2 pickle, so the "{" tells them apart.
    """
    try:
        with open(path, "rb") as f:
            head = f.read(9)
    except OSError as e:
        raise CheckpointError(f"{path}: cannot read: {e.strerror}") from e
    if head[8:9] == b"{":
        return None
    if len(head) > 1 and head[0] == 0x80 and 2 <= head[1] <= 5:
        return f"a pickle (protocol {head[1]})"
    if head[:4] == b"PK\x03\x04":
        try:  # torch.save's zip archive holds the pickle as <name>/data.pkl; listing reads no member
            with zipfile.ZipFile(path) as archive:
                pickled = next((n for n in archive.namelist() if n.endswith(".pkl")), None)
        except zipfile.BadZipFile:
            return None
        return pickled and f"a zip archive holding a pickle ({pickled}), as torch.save writes"
    return None


def _open(path, with_tensors: bool = False):
    if not str(path):  # Path("") would be ".", the current directory
        raise CheckpointError("no checkpoint path given")
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"{path}: is a directory, not a checkpoint file")
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if kind := _pickle_kind(path):
        raise CheckpointError(
            f"{path}: {kind}; refused without unpickling it, as unpickling can run any code: checkpoints are "
            "safetensors (to convert one you trust: torch.load it with weights_only=True, load the weights "
            "into an Agent and write that with fastadapt_ros.checkpoint.save_checkpoint)")
    try:
        metadata, tensors = read_safetensors(path, with_tensors)
    except Exception as e:  # safetensors raises several types for a damaged file
        raise CheckpointError(f"{path}: not a readable safetensors file: {e}") from e
    if METADATA_KEY not in metadata:
        raise CheckpointError(f"{path}: safetensors file without a '{METADATA_KEY}' header")
    try:
        info = CheckpointInfo.from_dict(json.loads(metadata[METADATA_KEY]))
    except CheckpointError as e:
        raise CheckpointError(f"{path}: {e}") from e
    except (ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"{path}: malformed checkpoint header: {e!r}") from e
    return tensors, info
