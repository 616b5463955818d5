"""World models of the six methods (see methods.py), fusion, objectives and actor-critic."""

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
