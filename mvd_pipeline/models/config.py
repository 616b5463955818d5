"""Typed configuration of the world model, the behaviour learner and the agent.

Flat dataclasses of plain types, so that a recipe loader can fill them from files and CLI overrides
with `dataclasses.replace`. Defaults follow DreamerV2's DMC settings (Hafner et al. 2021, configs.yaml
`dmc_vision`): deter 200, hidden 200, 32 x 32 categorical latents, KL balancing 0.8 with 1 free nat,
model lr 3e-4, actor/critic lr 8e-5, Adam eps 1e-5, gradient clip 100, horizon 15, gamma 0.99,
lambda 0.95, actor entropy 1e-4, dynamics backpropagation for continuous actions. Gaussian settings
follow Dreamer (v1): 30 stochastic units, min std 0.1, 3 free nats.

A *method* (see `methods.py`) only chooses `latent`, `objective` and `view_fusion`; every other field
is shared, so two methods at the same size differ only in those three choices.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class WorldModelConfig:
    # --- what the method is (set by the method table, not by hand) ---
    latent: str = "categorical"  # "gaussian" | "categorical"
    objective: str = "reconstruction"  # "reconstruction" | "contrastive" | "multiview_contrastive"
    view_fusion: str = "stack"  # "stack" (views on colour channels) | "poe" (product of experts)

    # --- sizes ---
    deter: int = 200  # GRU state h_t
    hidden: int = 200  # width of the RSSM's input/prior/posterior layers
    stoch: int = 32  # Gaussian: latent dimensions; categorical: number of variables
    classes: int = 32  # categorical only: classes per variable
    cnn_depth: int = 48  # channels of the first conv; doubled each stage (DreamerV2: 48)
    mlp_units: int = 400  # reward / continuation heads (DreamerV2: 4 x 400)
    mlp_layers: int = 4
    act: str = "elu"  # DreamerV2 uses ELU; "silu" is the DreamerV3 choice
    norm: bool = False  # LayerNorm in the RSSM's layers and the heads (DreamerV2: none; its GRU always has it)
    cnn_norm: bool = False  # channel LayerNorm in the conv stacks (DreamerV2: none; it costs two permutes)
    embed_norm: bool = False  # LayerNorm on the flattened image embedding, before the posterior and the NCE

    # --- latent distributions ---
    min_std: float = 0.1  # Gaussian: softplus(std) + min_std, keeps precisions <= 1/min_std^2
    unimix: float = 0.01  # categorical: probs = (1 - unimix) * softmax + unimix / classes
    # Categorical PoE: "mean" averages the views' class probabilities (the paper's V2 rule); "product"
    # multiplies them (normalised), so a view that cannot see a thing does not dilute one that can.
    categorical_fusion: str = "mean"

    # --- KL ---
    kl_scale: float = 1.0
    free_nats: float = -1.0  # < 0: 3.0 for Gaussian (Dreamer), 1.0 for categorical (DreamerV2 DMC)
    kl_balance: float = 0.8  # categorical only: weight of the prior-side term (DreamerV2)

    # --- reconstruction / heads ---
    image_loss_scale: float = 1.0
    reward_loss_scale: float = 1.0
    # Reward heads, each from its own initialisation and trained on the same targets. They agree where
    # the data was and spread apart where it was not; behavior.reward_pessimism reads that spread.
    reward_heads: int = 1
    # Reward overshooting (our option, off as in Dreamer): also predict r_{t+k} from the prior rolled
    # k = 1..K steps open loop from the posterior at t with the executed actions, each term weighted as
    # the one-step reward loss. The actor learns from such rollouts; on reacher, rolled with the expert's
    # actions, they predicted 0.01-0.16 reward a step on far targets while the real one rose to 2. One
    # reacher run with K = 5 finetuned worse than without (docs/results.md).
    reward_overshooting: int = 0
    continue_head: bool = False  # predict 1 - is_terminal (DMC never terminates: off, as DreamerV2)
    continue_loss_scale: float = 1.0

    # --- contrastive (Dreaming / Multi-View Dreaming) ---
    contrastive_dim: int = 256  # width of the state and embedding projections scored by a dot product
    contrastive_scale: float = 1.0  # weight of the whole InfoNCE, overshooting included (eq. 5: 1)
    crop_pad: int = 4  # random-shift crop: pad by this many pixels (replicate), crop back
    # "image": each image its own shift (DrQ, Dreaming). "sequence": one shift per sequence and view,
    # held over its steps. A 4-pixel shift moves a frame more than a reacher's arm moves in a step, so
    # with a shift per image the steps of one sequence are told apart by their shifts before their arms
    # (issue 25); with one per sequence they differ only where their frames do.
    crop_shift: str = "image"
    overshooting: int = 3  # K of eq. 5: NCE terms for k = 0..K (K = 0: one-step only); our choice
    overshooting_scale: float = 1.0  # weight of each k >= 1 term relative to k = 0
    # PoE only, which states anchor the k = 0 NCE term (the paper's Fig. 2 reads both ways): "fused"
    # (the PoE state against every view's crop), "per_view" (each view's own posterior state against
    # the other views' crops) or "both" (their mean). Overshooting always starts from the fused state.
    nce_anchor: str = "fused"
    # Scale each projected state and embedding feature to unit variance over the batch before scoring
    # (batch norm without its affine part), so that frames which differ in a few pixels still give
    # scores that differ; see objectives.multiview_info_nce.
    nce_standardize: bool = False
    # Steps of the same sequence at most this far from the anchor's are neither positive nor negative
    # (0: every other step is a negative, as in Dreaming); objectives.neighbours says why.
    nce_exclude_window: int = 0
    # > 0: score by cosine similarity / this temperature (SimCLR, MoCo; CURL-like sharpness from the first
    # update) instead of Dreaming's <P_s s, P_e e> / sqrt(contrastive_dim), whose scores start near 0
    nce_temperature: float = 0.0
    # Weight of a second InfoNCE term (same anchors, overshooting and positives) whose negatives are only
    # the other steps of the anchor's own sequence (0: off, the paper's objective). Across sequences a
    # reacher's target alone tells frames apart, so the paper's term is first solved by the target
    # while the 2-pixel arm is left unread (issue 25); within a sequence only what moves can.
    nce_sequence_scale: float = 0.0
    nce_state: str = "sample"  # the scored state: "sample" (h, z) or "mean" (h, E[z]); see world_model.loss
    # The encoder of the NCE's image side (the crops): "online", the encoder being trained (the paper;
    # most of its NCE gradient then comes through the crops, and at the start that gradient is noise,
    # issue 25), or "ema", a copy with no gradient that follows it by an exponential moving average
    # (CURL's key encoder), so the encoder learns only from what the state must predict.
    nce_target: str = "online"
    # "ema" only: the copy keeps this fraction of itself at each update (CURL's DMC value, encoder_tau
    # 0.05); 0 is a plain stop-gradient (the target is the current encoder, detached).
    nce_target_momentum: float = 0.95
    # PoE only: drop each view from the fusion with this probability per training sequence (at least
    # one is kept), while the NCE targets and the decoder still see every present view. Off in the
    # paper (it is silent); on, it trains single-camera filtering for the missing-camera study.
    view_dropout: float = 0.0
    probe_decoder: bool = True  # decoder-free methods: train a detached decoder for pictures
    # ... on this many sequences of each batch (0: all). It only draws pictures, so a few suffice:
    # at learn_small 4 of 16 sequences cut its share of an update by three quarters.
    probe_decoder_sequences: int = 4
    # ... on the first and every this-many-th update (1: every one). At learn_small it is 5% of an update;
    # 4 measured no faster beyond the CPU's drift (docs/speed.md), so every update draws.
    probe_decoder_every: int = 1

    # --- optimiser ---
    lr: float = 3e-4
    eps: float = 1e-5
    weight_decay: float = 1e-6
    grad_clip: float = 100.0


@dataclass
class BehaviorConfig:
    horizon: int = 15
    discount: float = 0.99
    return_lambda: float = 0.95
    mlp_units: int = 400  # actor and critic: DreamerV2 4 x 400
    mlp_layers: int = 4
    act: str = "elu"
    norm: bool = False  # LayerNorm in the actor and critic MLPs (DreamerV2: none)
    actor_min_std: float = 0.1
    actor_init_std: float = 1.0
    actor_entropy: float = 1e-4
    reinforce_mix: float = 0.0  # 0: pure dynamics backprop (DreamerV2 DMC); 1: pure REINFORCE
    # Imagined reward = mean - this * std over the world model's reward heads (MOPO's penalty, Yu et
    # al. 2020, on the reward only), so an actor trained on an offline model cannot profit from states
    # the data never showed. 0: off (Dreamer). Needs world_model.reward_heads >= 2. Measured on reacher it
    # changes nothing: the heads agree on the states the actor exploits (docs/results.md).
    reward_pessimism: float = 0.0
    target_update_every: int = 100  # hard copy of the critic every 100 updates (DreamerV2)
    target_update_fraction: float = 1.0  # 1: copy; < 1: EMA step of this size at each update
    actor_lr: float = 8e-5
    critic_lr: float = 8e-5
    eps: float = 1e-5
    weight_decay: float = 1e-6
    grad_clip: float = 100.0


@dataclass
class AgentConfig:
    world_model: WorldModelConfig = field(default_factory=WorldModelConfig)
    behavior: BehaviorConfig = field(default_factory=BehaviorConfig)
    bf16: bool = False  # torch.autocast(device_type, bfloat16) around the forward passes
    compile: bool = False  # torch.compile the encoder, decoder and the RSSM step functions
    # Every layer's start: "glorot" (DreamerV2: Glorot-uniform weights, zero biases) or "torch" (PyTorch's
    # defaults, under which a fresh posterior reads h_t 20x more than the image; models/init.py)
    init: str = "glorot"
    device: str = "cpu"


def resolved_free_nats(config: WorldModelConfig) -> float:
    if config.free_nats >= 0:
        return config.free_nats
    return 3.0 if config.latent == "gaussian" else 1.0


def agent_config_from_dict(data: dict) -> AgentConfig:
    """Inverse of `dataclasses.asdict(AgentConfig(...))` (e.g. from a checkpoint's JSON)."""
    data = dict(data)
    world_model = WorldModelConfig(**data.pop("world_model", {}))
    behavior = BehaviorConfig(**data.pop("behavior", {}))
    return AgentConfig(world_model=world_model, behavior=behavior, **data)
