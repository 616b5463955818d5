"""World models of the six methods (see methods.py), fusion, objectives and actor-critic.

Public API (other stages build on these names):

    agent = build_agent(method, num_views, action_dim, image_size=64, config=None)  # -> Agent
    learner = Learner(agent)            # owns the Adam(W) optimisers, clipping, bf16 / compile flags
    metrics = learner.update(batch)     # dict[str, float]; world model, then actor-critic

    batch = {"images": (B, T, V, 3, H, W) uint8, "action": (B, T, A) = a_{t-1},
             "reward": (B, T) = r_t, "is_first": (B, T) bool,
             optional "is_terminal": (B, T) bool, "view_mask": (B, T, V) bool}

    state = agent.initial_state(B); state = agent.observe(state, images, prev_action, is_first, view_mask)
    action = agent.act(state, deterministic); pictures = agent.decode(state)
    agent.imagine(state, actions); agent.open_loop_prediction(batch, context)

    Checkpoints: agent.state_dict() (tensors only -> safetensors), agent.describe() (JSON; rebuild with
    build_agent(...) and agent_config_from_dict), learner.state_dict()["optimizers"].

Modules: config.py (dataclass configs), encoder.py (conv encoder/decoder, MLP, crops), rssm.py (RSSM,
latent kinds), fusion.py (PoE), objectives.py (InfoNCE, overshooting, image loss), world_model.py,
behavior.py (actor-critic, lambda-returns), agent.py (Agent, Learner), methods.py (the table).
"""

from mvd_pipeline.models.agent import Agent, Learner
from mvd_pipeline.models.config import AgentConfig, BehaviorConfig, WorldModelConfig, agent_config_from_dict
from mvd_pipeline.models.fusion import fuse_categorical_experts, fuse_gaussian_experts
from mvd_pipeline.models.methods import METHODS, build_agent, get_method, method_config

__all__ = [
    "Agent",
    "AgentConfig",
    "BehaviorConfig",
    "Learner",
    "METHODS",
    "WorldModelConfig",
    "agent_config_from_dict",
    "build_agent",
    "fuse_categorical_experts",
    "fuse_gaussian_experts",
    "get_method",
    "method_config",
]
