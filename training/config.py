"""Typed training configuration with the thesis's per-environment defaults (table B.4).

Every field can be overridden on the command line as ``--set section.field=value`` (for
example ``--set ppo.lr=3e-4 --set vae.kl_weight=1``); the resolved config is saved as
``config.json`` next to the run's logs and checkpoints.
"""
from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from fastadapt_ros.architecture import (
    ActionDecoderArchitecture, AgentArchitecture, EncoderArchitecture, PolicyArchitecture, RewardDecoderArchitecture,
    StateDecoderArchitecture, default_architecture,
)
from sim_bridge.registry import ENV_IDS

#: varibad: the thesis's method. hyperx: variBAD with HyperX's exploration bonuses for
#: meta-training (thesis chapter 8). rl2: RL² (the same recurrent encoder trained end to end by
#: the RL loss, no decoder or KL). oracle: the multi-task upper bound, a policy that sees the true
#: task. belief_oracle: a policy given the exact belief over tasks, where the task distribution
#: can compute it (sparse HalfCheetahDir; thesis section 8.4.3), with or without HyperX's
#: hyper-state bonus (exploration.hyperstate_weight). Where there is another agent (thesis
#: chapter 7): meliba, a belief over its character m and mental state m_t learned by predicting
#: its moves; its ablations of section 7.4, meliba_m (m alone, a feed-forward decoder) and
#: meliba_flat (one latent of the same size from one layer, no hierarchy); and the LIOM baseline
#: (meliba_m's model, the policy given a sample of the belief). average: the feed-forward policy
#: on the state alone, no belief (the best response to the average task). All share the PPO settings.
MELIBA_ALGORITHMS = ("meliba", "meliba_m", "meliba_flat", "liom")
ALGORITHMS = ("varibad", "hyperx", "rl2", "oracle", "belief_oracle", *MELIBA_ALGORITHMS, "average")

#: The thesis gives Meta-World ML1 settings twice: the HyperX table's ML1 columns (appendix D.3,
#: reach, push and pick-place; the default) and variBAD's table B.4 (its ML1-Push column, which
#: is its PointRobot column). Elsewhere there is one table per environment.
TABLES = ("hyperx", "b4")


@dataclass(frozen=True)
class PPOConfig:
    num_processes: int = 16
    #: Environment steps per process between updates (policy_num_steps).
    num_steps: int = 800
    epochs: int = 16
    num_minibatch: int = 4
    clip: float = 0.1
    lr: float = 7e-4
    eps: float = 1e-8
    value_loss_coef: float = 0.5
    #: "mse" (half the squared error) or "huber" (smooth L1), which the thesis's code uses for
    #: every environment (ppo_use_huberloss) though its tables do not list it.
    value_loss: str = "mse"
    #: Keep each value prediction within ``clip`` of the rollout's, taking the larger of the
    #: clipped and unclipped losses (ppo_use_clipped_value_loss, likewise on in the thesis's code).
    clip_value_loss: bool = False
    entropy_coef: float = 0.01
    gamma: float = 0.97
    gae_lambda: float = 0.9
    max_grad_norm: float = 0.5
    #: Bootstrap at the BAMDP's time limit instead of treating it as terminal.
    use_proper_time_limits: bool = True
    #: Normalise rewards by a running std of the discounted return (norm_rew_for_policy).
    normalise_rewards: bool = True
    normalise_state: bool = True
    normalise_belief: bool = True


@dataclass(frozen=True)
class VAEConfig:
    lr: float = 1e-3
    #: Trajectories (whole BAMDP rollouts) kept for VAE training.
    buffer_size: int = 10_000
    batch_num_trajs: int = 10
    num_updates: int = 1
    #: Frames collected before the first VAE update.
    precollect_len: int = 5000
    kl_weight: float = 0.1
    #: Number of ELBO terms (posteriors) and decoded transitions sampled per trajectory (0: all).
    subsample_elbos: int = 50
    subsample_decodes: int = 50
    avg_elbo_terms: bool = False
    avg_reconstruction_terms: bool = False
    rew_loss_coef: float = 1.0
    #: Weight of the state reconstruction, when the architecture has a state decoder.
    state_loss_coef: float = 1.0
    #: VAE updates done once, when precollect_len frames have been collected, before RL uses
    #: the beliefs (0: none, as in all of the thesis's settings).
    pretrain_len: int = 0
    encoder_max_grad_norm: float = 1.0
    decoder_max_grad_norm: float = 1.0


@dataclass(frozen=True)
class ExplorationConfig:
    """HyperX's meta-training bonuses (see ``training.exploration``); both weights 0: none."""

    #: Initial weight of the hyper-state novelty bonus r_hyper (rpf_weight_hyperstate).
    hyperstate_weight: float = 0.0
    #: Initial weight of the VAE reconstruction-error bonus r_error (intrinsic_weight_vae_loss).
    vae_error_weight: float = 0.0
    #: "hyperstate": novelty of (state, belief); "state": of the state alone (variBAD + r(s));
    #: "belief": of the belief alone (r(b)).
    novelty_input: str = "hyperstate"
    #: Observation elements the novelty bonus sees, by name (state_expl_idx); empty: all.
    novelty_state_elements: tuple[str, ...] = ()
    #: Weights fall linearly to 0 at num_frames (intrinsic_rew_anneal_weight).
    anneal: bool = True
    #: Frames over which they fall; 0: num_frames. Set it to the first budget to go on training a
    #: finished run (--resume --set num_frames=N) with the bonuses left at 0.
    anneal_frames: int = 0
    #: Divide each bonus by a running std of its own discounted return (intrinsic_rew_normalise_rewards).
    normalise: bool = True
    #: Clip each normalised bonus to [-clip, clip] (intrinsic_rew_clip_rewards); 0: no clipping.
    clip: float = 0.0
    rnd_lr: float = 1e-4
    rnd_batch_size: int = 128
    #: Train the predictor every this many iterations (rpf_update_frequency) ...
    rnd_update_frequency: int = 1
    #: ... by this many gradient steps on batches of rnd_batch_size. The thesis's algorithm 8.1
    #: takes one; more make the novelty of a visited hyper-state fade faster.
    rnd_steps_per_update: int = 1
    rnd_buffer_size: int = 10_000
    rnd_output_dim: int = 128
    rnd_prior_layers: tuple[int, ...] = (256, 256)
    rnd_predictor_layers: tuple[int, ...] = (256, 256)
    #: Factor on the prior network's initial weights (rpf_init_weight_scale, "wsi").
    rnd_weight_scale: float = 10.0


class RunConfigRecord:
    """What every run's config (a dataclass) writes to ``config.json`` and checkpoints."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]):
        """The config ``to_dict`` wrote; an unknown field is a ValueError. A field of a type with a
        ``from_dict`` of its own (an architecture) is rebuilt by it, another dataclass field from
        its keywords."""
        unknown = set(data) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown config fields {', '.join(sorted(unknown))}")
        hints = typing.get_type_hints(cls)
        values = dict(data)
        for name, value in data.items():
            hint = hints[name]
            if hasattr(hint, "from_dict"):
                values[name] = hint.from_dict(value)
            elif dataclasses.is_dataclass(hint):
                values[name] = hint(**value)
        return cls(**values)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)


@dataclass(frozen=True)
class TrainConfig(RunConfigRecord):
    env_id: str = "HalfCheetahDir"
    algorithm: str = "varibad"
    seed: int = 0
    num_frames: int = 10_000_000
    episodes_per_task: int = 2
    architecture: AgentArchitecture = field(default_factory=AgentArchitecture)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    vae: VAEConfig = field(default_factory=VAEConfig)
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    #: Iterations between log rows and evaluations (on held-out tasks).
    log_interval: int = 10
    eval_interval: int = 50
    #: Tasks drawn for each evaluation; a finite task set of at most this many (Gridworld's 21
    #: goals) is rolled out once per task instead, which is exact.
    eval_tasks: int = 32
    #: Wall-clock seconds between saves of the training state and the agent, checked after every
    #: iteration (and at the end): a killed run loses at most this much. Time, not iterations,
    #: because a state with full replay buffers takes seconds to write (the multi-stage
    #: Gridworld's 1 GB about 6 s, ML1's 2-3 GB about 8 s); 0 saves after every iteration.
    save_period_s: float = 300.0
    #: Iterations between kept copies of the agent, ``snapshots/agent-FRAMES.safetensors`` in the
    #: run directory, to look at what it did at each stage of training (0: none).
    snapshot_interval: int = 0
    #: Let the RL loss train the encoder too (recomputing beliefs through time): RL², or an
    #: ablation of variBAD (thesis B.2). The rollout length must then be a multiple of the BAMDP's.
    rl_loss_through_encoder: bool = False
    #: Torch threads for training (the machine has 2 cores).
    num_threads: int = 2
    #: Threads that step the environments, each its share (MuJoCo releases the GIL while it
    #: steps). Two pay where MuJoCo's step dominates (AntDir's steps 1.2-1.6x) and cost where the
    #: Python around it is as long (HalfCheetah 0.7x, Meta-World 0.8-0.9x; trainer_speed.md).
    env_threads: int = 1
    #: Ray actors that step the environments, each its share, beside the trainer's process (0:
    #: none, in-process). The same trajectories and weights either way (``training.rollout_workers``).
    rollout_workers: int = 0
    #: A checkpoint whose agent (networks and normalisers) the run starts from instead of a new
    #: one, e.g. a snapshot, to go on from one stage of a run under other settings; the
    #: optimisers, buffers, bonuses and frame count start afresh. Empty: a new agent.
    init_from: str = ""

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TrainConfig":
        return _from_dict(cls, data)


def _from_dict(cls, data):
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in fields(cls):
        if f.name not in data:
            continue
        value, hint = data[f.name], hints[f.name]
        if hint is AgentArchitecture:
            kwargs[f.name] = AgentArchitecture.from_dict(value)
        elif dataclasses.is_dataclass(hint):
            kwargs[f.name] = _from_dict(hint, value)
        elif typing.get_origin(hint) is tuple:
            kwargs[f.name] = tuple(value)
        else:
            kwargs[f.name] = value
    return cls(**kwargs)


def default_config(env_id: str, algorithm: str = "varibad", table: str = TABLES[0]) -> TrainConfig:
    """The thesis's hyperparameters for ``env_id``: table B.4 (variBAD), the HyperX tables of
    appendix D.3 for the sparse task distributions of chapter 8 (all algorithms there). For
    Meta-World ML1, ``table`` picks which of the two tables that list it (``TABLES``)."""
    if env_id not in ENV_IDS:
        raise ValueError(f"unknown env {env_id!r}; choose one of {', '.join(ENV_IDS)}")
    if algorithm not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {algorithm!r}; choose one of {', '.join(ALGORITHMS)}")
    if table not in TABLES:
        raise ValueError(f"unknown table {table!r}; choose one of {', '.join(TABLES)}")
    if table != TABLES[0] and not _is_meta_world(env_id):
        raise ValueError(f"only Meta-World ML1 has a choice of table; {env_id} has one set of settings")
    base = _thesis_settings(TrainConfig(env_id=env_id, algorithm=algorithm,
                                        architecture=default_architecture(env_id)), table)
    architecture = base.architecture
    if algorithm in ("oracle", "belief_oracle"):
        from sim_bridge.registry import make_env

        env = make_env(env_id)
        if algorithm == "oracle":
            size, given = len(env.task_names), "task"
        else:
            try:
                size, given = len(env.exact_belief()), "exact_belief"
            except NotImplementedError:
                raise ValueError(f"belief_oracle needs an exact belief, which {env_id} does not have") from None
        architecture = replace(architecture, oracle_task_dim=size, oracle_input=given, reward_decoder=None,
                               state_decoder=None)
    if algorithm in MELIBA_ALGORITHMS:
        architecture = _meliba_architecture(env_id, algorithm, architecture)
    if algorithm == "average":
        architecture = replace(architecture, reward_decoder=None, state_decoder=None, belief_input="none")
    if algorithm == "rl2":
        # The policy reads the GRU through a wide head, not a 5-d bottleneck (thesis: RL² with a
        # 128-dimensional hidden state); table C.2's RL² has three GRU layers of 128.
        layers = {"gru_hidden_size": 128, "gru_layers": 3} if env_id in _MELIBA_LATENTS else {}
        architecture = replace(architecture, encoder=replace(architecture.encoder, latent_dim=128, **layers),
                               reward_decoder=None, state_decoder=None)
    config = replace(base, architecture=architecture, rl_loss_through_encoder=algorithm == "rl2")
    if algorithm == "hyperx":
        config = replace(config, exploration=_HYPERX_BONUSES.get(
            env_id, ExplorationConfig(hyperstate_weight=1.0, vae_error_weight=1.0)))
    if algorithm == "belief_oracle":  # no bonus unless asked for; HyperX's state elements if it is
        elements = _HYPERX_BONUSES.get(env_id, ExplorationConfig()).novelty_state_elements
        config = replace(config, exploration=ExplorationConfig(novelty_state_elements=elements))
    if algorithm in ("rl2", "average"):  # learned end to end, the features need no running normalisation; none
        config = replace(config, ppo=replace(config.ppo, normalise_belief=False))
    return config


#: Table C.2's sizes of m and of m_t (each): 2 for the Game of Chicken, 5 for the Treasure Hunt.
_MELIBA_LATENTS = {"GameOfChicken": 2, "TreasureHunt": 5}


def _meliba_architecture(env_id: str, algorithm: str, base: AgentArchitecture) -> AgentArchitecture:
    """Table C.2's model of the other agent on ``base``'s embeddings and GRU: m from the GRU's
    output, m_t two layers of 64 deeper (the encoder's [64*, 64^R, 64, 64^m_t]), and the decoder's
    [32^m, 64^m_t, 64, 64^R, 32], the state joining at its third layer (where the table is silent).
    MeLIBA-m drops m_t and the decoder's GRU, and so does LIOM, whose policy acts on a sample; the
    flat ablation draws the whole latent from the deepest layer."""
    from sim_bridge.registry import make_env

    moves = make_env(env_id).other_agent_actions
    if not moves:
        raise ValueError(f"{algorithm} models another agent, and {env_id} has none")
    m, m_t, deeper = _MELIBA_LATENTS.get(env_id, 2), _MELIBA_LATENTS.get(env_id, 2), (64, 64)
    decoder = ActionDecoderArchitecture(other_actions=moves)
    encoder = {
        "meliba": replace(base.encoder, latent_dim=m, temporal_latent_dim=m_t, temporal_layers=deeper),
        "meliba_m": replace(base.encoder, latent_dim=m),
        "liom": replace(base.encoder, latent_dim=m),
        "meliba_flat": replace(base.encoder, latent_dim=m + m_t, layers_after_gru=deeper),
    }[algorithm]
    if algorithm in ("meliba_m", "liom"):
        decoder = replace(decoder, gru_hidden_size=0)
    return replace(base, encoder=encoder, action_decoder=decoder, reward_decoder=None, state_decoder=None,
                   belief_input="sample" if algorithm == "liom" else "mean_logvar")


def _is_meta_world(env_id: str) -> bool:
    return "ML1" in env_id


#: HyperX's bonus settings per environment (appendix D.3); elsewhere both weights 1, on the whole state.
_HYPERX_BONUSES = {
    "TreasureMountain": ExplorationConfig(hyperstate_weight=1.0, vae_error_weight=1.0),
    "MultiStageGridworld": ExplorationConfig(hyperstate_weight=10.0, vae_error_weight=1.0, clip=10.0,
                                             rnd_buffer_size=10_000_000),
    "SparseHalfCheetahDir": ExplorationConfig(hyperstate_weight=1.0, vae_error_weight=1.0,
                                              novelty_state_elements=("torso/x",)),
    "SparseAntGoal": ExplorationConfig(hyperstate_weight=5.0, vae_error_weight=1.0, clip=10.0, rnd_update_frequency=3,
                                       rnd_buffer_size=1_000_000,
                                       novelty_state_elements=("qpos/root/x", "qpos/root/y")),
    **{env_id: ExplorationConfig(hyperstate_weight=1.0, vae_error_weight=1.0, clip=10.0)
       for env_id in ENV_IDS if _is_meta_world(env_id)},
}


#: Table B.4's PointRobot column, which is also its ML1-Push column.
_B4_POINT_ROBOT_PPO = PPOConfig(num_steps=200, epochs=2, num_minibatch=8, entropy_coef=0.001, gamma=0.99)
_B4_POINT_ROBOT_VAE = VAEConfig(batch_num_trajs=15, num_updates=3, kl_weight=1.0, subsample_elbos=0,
                                subsample_decodes=0, encoder_max_grad_norm=0.0, decoder_max_grad_norm=0.0)


def _thesis_settings(base: TrainConfig, table: str) -> TrainConfig:
    env_id, arch = base.env_id, base.architecture
    if env_id == "Gridworld":
        return replace(
            base, num_frames=20_000_000, episodes_per_task=4,
            ppo=PPOConfig(num_steps=60, epochs=2, num_minibatch=4, clip=0.05, entropy_coef=0.01, gamma=0.95,
                          gae_lambda=0.95, use_proper_time_limits=False, value_loss="huber", clip_value_loss=True),
            vae=VAEConfig(buffer_size=100_000, batch_num_trajs=25, num_updates=3, kl_weight=0.01,
                          subsample_elbos=0, subsample_decodes=0, encoder_max_grad_norm=0.0,
                          decoder_max_grad_norm=0.0),
        )
    if env_id == "SparsePointRobot":
        return replace(base, episodes_per_task=3, ppo=_B4_POINT_ROBOT_PPO, vae=_B4_POINT_ROBOT_VAE)
    # MeLIBA's table C.2. The Game of Chicken's rollouts of 2,080 frames are 16 processes of 10
    # games, the Treasure Hunt's of 1,600 16 processes of one.
    if env_id == "GameOfChicken":
        return _table_c2(base, 10_000_000, num_steps=130, num_minibatch=8, batch_num_trajs=50,
                         precollect_len=208_000, pretrain_len=5000)
    if env_id == "TreasureHunt":
        return _table_c2(base, 25_000_000, num_steps=100, num_minibatch=4, batch_num_trajs=15,
                         precollect_len=32_000, pretrain_len=1000)
    # The sparse task distributions of chapter 8, from the HyperX tables. Where the table reads
    # 150 rollout steps for Treasure Mountain's H = 100, 200 keeps whole BAMDPs per rollout. Its
    # policy acts in [-1, 1], a tenth of which is the step, and its critic has layers of its own,
    # as in the thesis's code (with one trunk, s2 did not take hold: README).
    if env_id == "TreasureMountain":
        return replace(
            base, num_frames=80_000_000, episodes_per_task=1,
            architecture=replace(
                arch, encoder=replace(arch.encoder, latent_dim=25),
                policy=PolicyArchitecture(state_embedding_dim=0, belief_embedding_dim=0, layers=(128, 128),
                                          squash_action_mean=False, normalised_actions=True, separate_critic=True),
                reward_decoder=replace(arch.reward_decoder, normalise_targets=True),
                state_decoder=StateDecoderArchitecture()),
            ppo=PPOConfig(num_steps=200, epochs=2, num_minibatch=8, clip=0.05, entropy_coef=0.001,
                          normalise_state=False, normalise_belief=False),
            vae=VAEConfig(batch_num_trajs=15, precollect_len=100, kl_weight=1.0, subsample_elbos=0,
                          subsample_decodes=0, avg_elbo_terms=True),
        )
    if env_id == "MultiStageGridworld":
        return replace(
            base, num_frames=100_000_000, episodes_per_task=1,
            architecture=replace(
                arch, encoder=EncoderArchitecture(latent_dim=10, action_embedding_size=0),
                policy=PolicyArchitecture(state_embedding_dim=32, belief_embedding_dim=32, layers=(64,),
                                          squash_action_mean=False),
                reward_decoder=RewardDecoderArchitecture(layers=(64, 64), input_prev_state=False,
                                                         input_action=False)),
            ppo=PPOConfig(num_steps=50, epochs=8, num_minibatch=4, clip=0.05, eps=1e-5, entropy_coef=0.1,
                          gamma=0.98, gae_lambda=0.95, use_proper_time_limits=False),
            vae=VAEConfig(buffer_size=100_000, batch_num_trajs=25, kl_weight=0.1, subsample_elbos=0,
                          subsample_decodes=0),
        )
    if env_id == "SparseHalfCheetahDir":
        return replace(
            base, num_frames=30_000_000, episodes_per_task=1,
            architecture=replace(arch, policy=replace(arch.policy, state_embedding_dim=32, belief_embedding_dim=32,
                                                      squash_action_mean=False)),
            ppo=PPOConfig(num_steps=200, epochs=2, num_minibatch=4, entropy_coef=1e-4, normalise_belief=False),
            vae=VAEConfig(precollect_len=500, kl_weight=1.0, subsample_elbos=0, subsample_decodes=0,
                          avg_elbo_terms=True),
        )
    if env_id == "SparseAntGoal":
        # The table reads 9 rollouts per task; the thesis's results show 6 episodes, used here.
        return replace(
            base, num_frames=400_000_000, episodes_per_task=6,
            architecture=replace(arch, encoder=replace(arch.encoder, latent_dim=2),
                                 policy=replace(arch.policy, layers=(128, 128, 128))),
            ppo=PPOConfig(num_steps=1200, epochs=2, num_minibatch=8, lr=3e-4, entropy_coef=1e-3, gamma=0.99,
                          normalise_rewards=False),
            vae=VAEConfig(num_updates=10, precollect_len=50_000, kl_weight=1.0, avg_elbo_terms=True,
                          subsample_decodes=0),
        )
    if _is_meta_world(env_id):
        return _table_b4_meta_world_settings(base) if table == "b4" else _meta_world_settings(base)
    if env_id == "HumanoidDir":
        # Table B.4 has no Humanoid column: CheetahDir's, with a fifth of its VAE buffer, because
        # 10,000 trajectories of 376-element observations would hold 12 GB (and every save them).
        return replace(base, vae=replace(base.vae, buffer_size=2000))
    return base  # MuJoCo locomotion: the CheetahDir column of table B.4


def _table_c2(base: TrainConfig, num_frames: int, num_steps: int, num_minibatch: int, batch_num_trajs: int,
              precollect_len: int, pretrain_len: int) -> TrainConfig:
    """MeLIBA's table C.2 (all its methods): PPO with Adam for its RMSProp, its value clip (0.1) the
    PPO clip, entropy 0.2, gamma 1; the VAE on 2,500 unique games, KL weight 0.05, pretrained."""
    return replace(
        base, num_frames=num_frames, episodes_per_task=1,
        ppo=PPOConfig(num_steps=num_steps, epochs=2, num_minibatch=num_minibatch, clip=0.1, entropy_coef=0.2,
                      gamma=1.0, gae_lambda=0.9, use_proper_time_limits=False),
        vae=VAEConfig(buffer_size=2500, batch_num_trajs=batch_num_trajs, kl_weight=0.05,
                      precollect_len=precollect_len, pretrain_len=pretrain_len, subsample_elbos=0,
                      subsample_decodes=0, encoder_max_grad_norm=0.0, decoder_max_grad_norm=0.0),
    )


def _meta_world_settings(base: TrainConfig) -> TrainConfig:
    """Meta-World ML1, from the HyperX table's ML1 columns (complete for reach, push and pick-place;
    table B.4 has push only): 2 episodes, 8 processes x 600 steps (the table's garbled "009" read
    as 600), VAE on 50 sampled ELBO terms and decodes (v3's episodes are 500 steps, v1's 150),
    5e7 frames (the thesis's Meta-World budget), reward targets normalised. Pick-place also
    decodes states, with wider decoders.
    """
    arch = base.architecture
    pick_place = "PickPlace" in base.env_id
    decoder_layers = (128, 64, 32) if pick_place else (64, 32)
    return replace(
        base, num_frames=50_000_000, episodes_per_task=2,
        architecture=replace(
            arch, policy=replace(arch.policy, layers=(128, 128), squash_action_mean=False),
            reward_decoder=replace(arch.reward_decoder, layers=decoder_layers, normalise_targets=True),
            state_decoder=StateDecoderArchitecture(layers=decoder_layers) if pick_place else None),
        ppo=PPOConfig(num_processes=8, num_steps=600, epochs=2, num_minibatch=8, entropy_coef=1e-3),
        vae=VAEConfig(num_updates=3 if pick_place else 1, kl_weight=1.0),
    )


def _table_b4_meta_world_settings(base: TrainConfig) -> TrainConfig:
    """Meta-World ML1 from table B.4's ML1-Push column (variBAD's own, that of table 6.1): its
    PointRobot settings, 3 episodes, 16 processes x 200 steps, policy [128, 128, 128], gamma 0.99,
    three VAE updates of 15 trajectories per iteration, a reward decoder of the next state alone,
    no gradient clipping; the rest (5e7 frames, normalised reward targets) as the HyperX table. Where
    the table decodes every ELBO term, 50 sampled terms and decodes keep an iteration about as
    long as its rollout on a CPU (all of them: a quarter of the frames per second).
    """
    if "PickPlace" in base.env_id:
        raise ValueError("table B.4 has no pick-place column; its ML1 settings are the HyperX table's")
    hyperx_table = _meta_world_settings(base)
    arch = hyperx_table.architecture
    return replace(
        hyperx_table, episodes_per_task=3,
        architecture=replace(arch, policy=default_architecture("SparsePointRobot").policy,
                             reward_decoder=replace(arch.reward_decoder, input_prev_state=False, input_action=False)),
        ppo=_B4_POINT_ROBOT_PPO,
        vae=replace(_B4_POINT_ROBOT_VAE, subsample_elbos=50, subsample_decodes=50),
    )


def config_differences(a: dict, b: dict, prefix: str = "") -> list[tuple[str, Any, Any]]:
    """Where two nested config dicts differ: (dotted key, a's value, b's value), by key."""
    found = []
    for key in sorted(set(a) | set(b)):
        if isinstance(a.get(key), dict) and isinstance(b.get(key), dict):
            found += config_differences(a[key], b[key], f"{prefix}{key}.")
        elif a.get(key) != b.get(key):
            found.append((f"{prefix}{key}", a.get(key), b.get(key)))
    return found


def describe_differences(a: dict, b: dict, prefix: str, a_name: str, b_name: str, most: int = 4) -> str:
    """``config_differences`` in words, values as ``--set`` takes them: "x.y: true (a_name), false (b_name)"."""
    found = config_differences(a, b, prefix)
    said = [f"{key}: {json.dumps(x)} ({a_name}), {json.dumps(y)} ({b_name})" for key, x, y in found[:most]]
    return "; ".join(said + ([f"{len(found) - most} more"] if len(found) > most else []))


def apply_overrides(config, overrides: list[str]):
    """Apply ``section.field=value`` strings to a config (``TrainConfig`` or
    ``GradientMetaConfig``); values are parsed as JSON when they can be."""
    data = config.to_dict()
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ValueError(f"override {item!r} is not of the form key=value")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        *path, last = key.split(".")
        node = data
        for part in path:
            if not isinstance(node, dict) or part not in node:
                raise ValueError(f"unknown config section {key!r}")
            node = node[part]
        if not isinstance(node, dict) or last not in node:
            raise ValueError(f"unknown config field {key!r}")
        old = node[last]
        if isinstance(old, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        optional = old is None or value is None  # e.g. architecture.state_decoder, set from JSON
        if not optional and type(old) is not type(value) and not (isinstance(old, (list, tuple))
                                                                 and isinstance(value, list)):
            raise ValueError(f"{key} must be of type {type(old).__name__}, got {value!r}")
        node[last] = value
    if data.get("num_frames", 1) < 1:  # a run of no iterations would have no agent to save
        raise ValueError(f"num_frames must be positive, got {data['num_frames']}")
    return type(config).from_dict(data)
