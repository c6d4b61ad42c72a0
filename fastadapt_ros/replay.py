"""Feed a recorded run into an agent offline (no DDS) and compare with what was recorded.

    python -m fastadapt_ros.replay RUN.mcap                      # the recorded agent: reproduce it
    python -m fastadapt_ros.replay RUN.mcap --checkpoint A.safetensors [--plot A.png]
    ros2 run fastadapt_ros replay RUN.mcap ...                   # the same, installed

The transitions are replayed from the first task start in the recording (where the belief is
the prior), each with the action the sim applied before it, through the same ``OnlineAgent``
the policy node runs. With the checkpoint that made the recording the beliefs and (for a
deterministic policy) the actions must come out as recorded; with another checkpoint A it shows
how A's belief behaves on B's behaviour (thesis §9.3): its surprise and what A would have done.
A CAVIA or MAML run replays with the recorded seed of its action noise: its contexts, inner steps
and actions, sampled ones included, must come out as recorded.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fastadapt_ros.checkpoint import CheckpointError, load_deployable
from fastadapt_ros.online_agent import ContextOnlineAgent, StreamFollower, TransitionRejected, follower_for
from fastadapt_ros.recording import Recording, RecordingError, recording_parser
from fastadapt_ros.recording_report import BeliefTrace, plot_recording

TOLERANCE = 1e-5


@dataclass
class ReplayResult:
    steps: list[int] = field(default_factory=list)
    means: list[np.ndarray] = field(default_factory=list)
    logvars: list[np.ndarray] = field(default_factory=list)
    actions: dict[int, np.ndarray] = field(default_factory=dict)
    surprises: dict[int, float] = field(default_factory=dict)
    contexts: dict[int, np.ndarray] = field(default_factory=dict)  # a CAVIA or MAML agent's, as published
    belief_error: float = 0.0  # largest |replayed - recorded| over the compared beliefs (or contexts)
    action_error: float = 0.0
    compared_beliefs: int = 0
    compared_actions: int = 0
    missing_actions: int = 0  # steps whose previous action the recording lacks

    def trace(self) -> BeliefTrace:
        steps = sorted(self.surprises)
        return BeliefTrace(np.array(self.steps), np.array(self.means), np.array(self.logvars),
                           np.array(steps, dtype=int), np.array([self.surprises[s] for s in steps]))


def replay(rec: Recording, online: StreamFollower) -> ReplayResult:
    starts = [i for i, (_, tr) in enumerate(rec.transitions) if tr.new_task]
    if not starts:
        raise RecordingError(f"{rec.path}: no task starts in the recording, so the belief at its first step "
                             "is unknown; record from before a task starts")
    result = ReplayResult()
    for data, tr in rec.transitions[starts[0]:]:
        prev = None
        if not tr.episode_start:
            prev = rec.actions.get(tr.step - 1)
            result.missing_actions += prev is None
        try:
            out = online.step(rec.label, data, prev_action=prev)
        except TransitionRejected as e:
            raise RecordingError(f"{rec.path}: step {tr.step}: {e}") from None
        update = online.finish_step()
        result.steps.append(tr.step)
        result.actions[tr.step] = out.action
        if tr.step in rec.actions:
            result.action_error = max(result.action_error, float(np.abs(out.action - rec.actions[tr.step]).max()))
            result.compared_actions += 1
        if isinstance(online, ContextOnlineAgent):
            published = online.published_context(out, update)
            if published is not None:  # as the node's message carries it
                context, change = published
                context = np.append(context, [] if change is None else [change]).astype(np.float32)
                result.contexts[tr.step] = context
                if tr.step in rec.contexts and rec.contexts[tr.step].shape == context.shape:
                    error = float(np.abs(context - rec.contexts[tr.step]).max())
                    result.belief_error = max(result.belief_error, error)
                    result.compared_beliefs += 1
            continue
        mean, logvar = out.belief_mean, out.belief_logvar
        result.means.append(mean)
        result.logvars.append(logvar)
        surprise = online.last_surprise()
        if surprise is not None:
            result.surprises[tr.step] = surprise.surprise
        if tr.step in rec.beliefs:
            rec_mean, rec_logvar = rec.beliefs[tr.step]
            error = max(np.abs(mean - rec_mean).max(), np.abs(logvar - rec_logvar).max())
            result.belief_error = max(result.belief_error, float(error))
            result.compared_beliefs += 1
    return result


def recorded_checkpoint(rec: Recording) -> dict:
    if not rec.models:
        raise RecordingError(f"{rec.path}: the recording does not say which checkpoint acted (no "
                             "/policy_node/model); pass --checkpoint")
    if len({m["sha256"] for m in rec.models}) > 1:
        raise RecordingError(f"{rec.path}: the checkpoint was swapped during the recording; pass --checkpoint")
    return rec.models[0]


def main(argv=None) -> None:
    parser = recording_parser("fastadapt_ros.replay", __doc__)
    parser.add_argument("--checkpoint", help="agent to replay (default: the one that made the recording)")
    parser.add_argument("--plot", type=Path, help="plot the replayed belief and surprise to this file")
    args = parser.parse_args(argv)
    try:
        rec = Recording.load(args.recording)
        recorded = recorded_checkpoint(rec) if not args.checkpoint else (rec.models[0] if rec.models else None)
        path = args.checkpoint or recorded["checkpoint"]
        agent, info = load_deployable(path)
        if info.observation_space.names != rec.obs_names:
            raise CheckpointError(f"{path} is for {info.env_id}; the recording's observations differ")
        deterministic = bool((recorded or {}).get("deterministic", True))
        online = follower_for(agent, info, deterministic, int((recorded or {}).get("seed", 0)),
                              (recorded or {}).get("inner_steps"))
        if args.plot and isinstance(online, ContextOnlineAgent):
            raise CheckpointError(f"{path}: a {info.algorithm} agent has a context, not a belief, to plot; "
                                  "leave out --plot")
        result = replay(rec, online)
    except (RecordingError, CheckpointError) as e:
        raise SystemExit(f"error: {e}") from None

    same = recorded is not None and hashlib.sha256(Path(path).read_bytes()).hexdigest() == recorded["sha256"]
    made_by = f"{recorded['algorithm']} {recorded['checkpoint']}" if recorded else "an unrecorded agent"
    print(f"{args.recording}: {len(result.steps)} steps from step {result.steps[0]}, made by {made_by}")
    print(f"replayed with {path} ({info.algorithm}, {info.frames} frames)"
          f"{' - the recorded checkpoint' if same else ''}")
    if result.missing_actions:
        print(f"warning: {result.missing_actions} steps lack the recorded action before them; "
              "the replayed agent's own action stood in")
    surprises = np.array(list(result.surprises.values()))
    action_gap = np.mean([np.abs(result.actions[s] - rec.actions[s]).mean() for s in result.actions
                          if s in rec.actions])
    kind = "context" if result.contexts else "belief"
    print(f"{kind}: {result.compared_beliefs} compared, max |replayed - recorded| {result.belief_error:.2e}")
    print(f"action: {result.compared_actions} compared, max |replayed - recorded| {result.action_error:.2e}, "
          f"mean {action_gap:.3g}")
    if surprises.size:
        print(f"surprise: mean {surprises.mean():.4g}, median {np.median(surprises):.4g}, max {surprises.max():.4g}")
    if same:
        sampled_alike = not deterministic and not result.contexts  # a belief agent's samples are not seeded
        reproduced = result.belief_error <= TOLERANCE and (sampled_alike or result.action_error <= TOLERANCE)
        print(f"reproduced: the recorded {kind}s and actions" if reproduced else
              f"NOT reproduced (tolerance {TOLERANCE})")
        if not reproduced:
            raise SystemExit(1)
    if args.plot:
        env = info.env_id
        plot_recording(rec, result.trace(), args.plot, f"{args.recording.name}: {env}, belief of {Path(path).name}")
        print(f"plot: {args.plot}")


if __name__ == "__main__":
    main()
