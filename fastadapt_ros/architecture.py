"""Network architectures of the deployed agent, with the thesis's per-environment defaults.

The defaults are the variBAD columns of thesis table B.4 (Gridworld, CheetahDir, PointRobot);
environments the table does not list use the CheetahDir column (MuJoCo locomotion).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any


@dataclass(frozen=True)
class EncoderArchitecture:
    """variBAD's recurrent encoder q(m | history)."""

    latent_dim: int = 5
    state_embedding_size: int = 32
    #: 0 leaves the action out of the encoder's input (Gridworld).
    action_embedding_size: int = 16
    reward_embedding_size: int = 16
    layers_before_gru: tuple[int, ...] = ()
    gru_hidden_size: int = 128
    #: GRU layers stacked, each of gru_hidden_size (table C.2's RL²: three of 128); the hidden
    #: state is all of theirs, the layers after read the top one.
    gru_layers: int = 1
    layers_after_gru: tuple[int, ...] = ()
    #: The GRU's weights orthogonal and biases 0, as the thesis's code starts them (else
    #: PyTorch's default, uniform).
    orthogonal_gru: bool = False
    #: The prior is learned, as in the thesis's code: the heads' output for the zero hidden state,
    #: regularised towards N(0, I) by the ELBO's first KL term (else N(0, I) itself, no KL).
    learned_prior: bool = False
    #: MeLIBA's hierarchy (thesis section 7.2.2): a second part of the latent, the other agent's
    #: changing mental state m_t, from ``temporal_layers`` stacked on the layers the first part
    #: (its permanent character m, ``latent_dim``) comes from. One Gaussian over (m, m_t). 0: none.
    temporal_latent_dim: int = 0
    temporal_layers: tuple[int, ...] = ()

    @property
    def belief_size(self) -> int:
        """Width of the whole latent (m and m_t)."""
        return self.latent_dim + self.temporal_latent_dim


@dataclass(frozen=True)
class PolicyArchitecture:
    """Actor-critic on (state, belief)."""

    #: Width of the tanh embedding of the normalised state; 0 feeds the state unembedded.
    state_embedding_dim: int = 64
    #: Width of the tanh embedding of the normalised belief; 0 feeds it unembedded.
    belief_embedding_dim: int = 64
    layers: tuple[int, ...] = (128, 128)
    #: tanh on the Gaussian mean before sampling (thesis: norm_actions_pre_sampling).
    squash_action_mean: bool = True
    initial_log_std: float = 0.0
    #: The Gaussian acts in [-1, 1], mapped linearly onto the action box's bounds (as the thesis's
    #: Treasure Mountain code steps by 0.1 x an action in [-1, 1]), so that its noise and its mean's
    #: updates are on the box's scale. Off, it acts in the box's own units, clipped to it.
    normalised_actions: bool = False
    #: The value head has tanh layers of its own (``layers`` wide) instead of sharing the actor's,
    #: as in the thesis's code, where actor and critic share only the embeddings: with one trunk
    #: the value loss's gradients shape the features the actions are computed from.
    separate_critic: bool = False
    #: How new weights are drawn. "normc": every layer normc (columns of unit norm). "varibad_code":
    #: as the thesis's code, hidden layers normc with tanh's gain 5/3, the embeddings and the value
    #: head PyTorch's default, the action head normc scaled by 0.01 in both.
    initialisation: str = "normc"


@dataclass(frozen=True)
class RewardDecoderArchitecture:
    """variBAD's reward decoder p(r | m, s, a, s'), trained with the encoder (the VAE)."""

    layers: tuple[int, ...] = (64, 32)
    #: "gaussian" (squared error) or "bernoulli" (the probability that the reward is the goal's).
    likelihood: str = "gaussian"
    input_prev_state: bool = True
    input_action: bool = True
    state_embedding_size: int = 32
    action_embedding_size: int = 16
    #: Gaussian only: predict the reward divided by the largest |reward| seen in training, at
    #: least 1 (normalise_rew_targets), so that its error is on the state decoder's scale.
    normalise_targets: bool = False
    #: For states that are integer cells of a grid of this shape: the latent alone goes through
    #: the layers to one output per cell, and the next state's cell picks the output (the
    #: thesis's Gridworld decoder, multihead_for_reward); the state, action and embedding
    #: settings above then go unused. Empty: one output from the latent and the transition.
    cell_grid: tuple[int, ...] = ()


@dataclass(frozen=True)
class StateDecoderArchitecture:
    """variBAD's optional state decoder p(s' | m, s, a) (off in all of the thesis's settings)."""

    layers: tuple[int, ...] = (64, 32)
    state_embedding_size: int = 32
    action_embedding_size: int = 16


@dataclass(frozen=True)
class ActionDecoderArchitecture:
    """MeLIBA's model of the other agent, p(u_k | s_k, m, m_k): its future actions from a latent.

    In the reverse of the encoder's hierarchy (thesis figure 7.1): m enters the first layer, m_t
    the second, the state the third; a GRU then carries the mental state along the future states,
    feed-forward where ``gru_hidden_size`` is 0 (MeLIBA-m's and LIOM's decoder).
    """

    #: How many moves the other agent has (its discrete action space).
    other_actions: int
    permanent_layer: int = 32
    temporal_layer: int = 64
    state_embedding_size: int = 32
    layers: tuple[int, ...] = (64,)
    gru_hidden_size: int = 64
    output_layers: tuple[int, ...] = (32,)


#: AgentArchitecture.belief_input: how many numbers it takes of each latent element.
BELIEF_INPUT_WIDTHS = {"mean_logvar": 2, "sample": 1, "none": 0}


@dataclass(frozen=True)
class AgentArchitecture:
    encoder: EncoderArchitecture = field(default_factory=EncoderArchitecture)
    policy: PolicyArchitecture = field(default_factory=PolicyArchitecture)
    #: None for agents without a learned belief model (the oracle).
    reward_decoder: RewardDecoderArchitecture | None = field(default_factory=RewardDecoderArchitecture)
    state_decoder: StateDecoderArchitecture | None = None
    #: 0: the policy conditions on the belief. n > 0: on the true task (n numbers) instead, the
    #: multi-task oracle baseline; it needs the task, so it is for evaluation, not deployment.
    oracle_task_dim: int = 0
    #: What the oracle is given: "task" (the true task) or "exact_belief" (the exact posterior
    #: over tasks, the belief oracle of thesis section 8.4.3).
    oracle_input: str = "task"
    #: The encoder and decoders take states through the agent's running observation normaliser
    #: (the policy's) instead of raw, as the thesis has them. Raw, a Meta-World hand position
    #: that moves by centimetres barely changes their first layer's output.
    vae_normalised_states: bool = False
    #: MeLIBA's decoder of the other agent's actions (then there is no reward decoder).
    action_decoder: ActionDecoderArchitecture | None = None
    #: What the policy sees of the belief: "mean_logvar"; "sample", one draw from it per step
    #: (LIOM's, thesis section 7.4), which is its mean when acting deterministically; or "none",
    #: the feed-forward policy on the state alone (the thesis's average policy).
    belief_input: str = "mean_logvar"

    def __post_init__(self):
        if self.belief_input not in BELIEF_INPUT_WIDTHS:
            raise ValueError(f"belief_input must be one of {', '.join(BELIEF_INPUT_WIDTHS)}, got {self.belief_input!r}")

    @property
    def policy_condition_size(self) -> int:
        """Width of what the policy conditions on besides the state."""
        if self.oracle_task_dim:
            return self.oracle_task_dim
        return self.encoder.belief_size * BELIEF_INPUT_WIDTHS[self.belief_input]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "AgentArchitecture":
        def tuples(d):
            return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}

        reward, state, actions = data.get("reward_decoder"), data.get("state_decoder"), data.get("action_decoder")
        return cls(EncoderArchitecture(**tuples(data["encoder"])), PolicyArchitecture(**tuples(data["policy"])),
                   RewardDecoderArchitecture(**tuples(reward)) if reward else None,
                   StateDecoderArchitecture(**tuples(state)) if state else None, data.get("oracle_task_dim", 0),
                   data.get("oracle_input", "task"), data.get("vae_normalised_states", False),
                   ActionDecoderArchitecture(**tuples(actions)) if actions else None,
                   data.get("belief_input", "mean_logvar"))


def _table_c2(latent_dim: int, state_embedding_size: int, gru_hidden_size: int) -> AgentArchitecture:
    """MeLIBA's table C.2 (its variBAD-style defaults; ``training.config`` makes the MeLIBA model)."""
    return AgentArchitecture(
        EncoderArchitecture(latent_dim=latent_dim, state_embedding_size=state_embedding_size, action_embedding_size=16,
                            reward_embedding_size=16, gru_hidden_size=gru_hidden_size),
        PolicyArchitecture(state_embedding_dim=0, belief_embedding_dim=0, layers=(128, 128),
                           squash_action_mean=False),
        RewardDecoderArchitecture(input_prev_state=False, input_action=True, action_embedding_size=16),
    )


_MUJOCO = AgentArchitecture()
DEFAULT_ARCHITECTURES: dict[str, AgentArchitecture] = {
    # Where table B.4 is silent, as the thesis's code has it: the critic on layers of its own, the
    # decoder giving every cell's goal probability from the latent alone, and its initialisation.
    "Gridworld": AgentArchitecture(
        EncoderArchitecture(latent_dim=5, state_embedding_size=8, action_embedding_size=0,
                            reward_embedding_size=8, gru_hidden_size=64, orthogonal_gru=True),
        PolicyArchitecture(state_embedding_dim=16, belief_embedding_dim=16, layers=(32,),
                           squash_action_mean=False, separate_critic=True, initialisation="varibad_code"),
        RewardDecoderArchitecture(layers=(32, 32), likelihood="bernoulli", input_prev_state=False,
                                  input_action=False, state_embedding_size=8, action_embedding_size=0,
                                  cell_grid=(5, 5)),
    ),
    # Table C.2 and appendix C.3 (MeLIBA's): state, action and reward embedded by 32, 16 and 16, a
    # two-dimensional latent (its m and m_t), the policy on [128, 128] tanh; the GRU's size, not
    # legible in the table, 64. The payoff depends on both moves: the agent's own, and the
    # other's, which the next observation holds.
    "GameOfChicken": _table_c2(latent_dim=2, state_embedding_size=32, gru_hidden_size=64),
    # Table C.2's Treasure Hunt column: embeddings of 64, 16 and 16, a GRU of 128.
    "TreasureHunt": _table_c2(latent_dim=5, state_embedding_size=64, gru_hidden_size=128),
    "SparsePointRobot": replace(
        _MUJOCO, policy=replace(_MUJOCO.policy, layers=(128, 128, 128), squash_action_mean=False),
        reward_decoder=RewardDecoderArchitecture(input_prev_state=False, input_action=False),
    ),
}


def default_architecture(env_id: str) -> AgentArchitecture:
    return DEFAULT_ARCHITECTURES.get(env_id, _MUJOCO)
