"""The method table: each method is a row over the shared parts, never a copied file.

| method       | latent      | objective             | views                 |
|--------------|-------------|-----------------------|-----------------------|
| dreamer      | gaussian    | reconstruction        | stacked on channels   |
| dreamerv2    | categorical | reconstruction        | stacked               |
| dreaming     | gaussian    | contrastive           | stacked               |
| dreamingv2   | categorical | contrastive           | stacked               |
| mvdreaming   | gaussian    | multiview_contrastive | PoE over views        |
| mvdreamingv2 | categorical | multiview_contrastive | PoE (averaged probs)  |

Any number of views V >= 1 works for every row; with V = 1 the rows are the single-view methods.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from mvd_pipeline.errors import UserError
from mvd_pipeline.image_size import IMAGE_SIZE
from mvd_pipeline.models.agent import Agent
from mvd_pipeline.models.config import AgentConfig


@dataclass(frozen=True)
class Method:
    name: str
    latent: str
    objective: str
    view_fusion: str
    label: str  # as the paper's Table 1 prints it
    summary: str

    @property
    def multi_view(self) -> bool:
        return self.view_fusion == "poe"


# In the paper's Table 1 column order (the reproduced table prints them so).
METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method(
            "mvdreaming", "gaussian", "multiview_contrastive", "poe", "MVDreaming", "Multi-View Dreaming: Gaussian PoE"
        ),
        Method(
            "mvdreamingv2",
            "categorical",
            "multiview_contrastive",
            "poe",
            "MVDreamingV2",
            "Multi-View DreamingV2: averaged probs",
        ),
        Method(
            "dreamer", "gaussian", "reconstruction", "stack", "Dreamer", "Dreamer: Gaussian RSSM, pixel reconstruction"
        ),
        Method(
            "dreamerv2",
            "categorical",
            "reconstruction",
            "stack",
            "DreamerV2",
            "DreamerV2: categorical RSSM, reconstruction",
        ),
        Method("dreaming", "gaussian", "contrastive", "stack", "Dreaming", "Dreaming: decoder-free InfoNCE with crops"),
        Method("dreamingv2", "categorical", "contrastive", "stack", "DreamingV2", "DreamingV2: categorical Dreaming"),
    )
}


def get_method(name: str) -> Method:
    try:
        return METHODS[name]
    except KeyError:
        raise UserError(f"unknown method {name!r}; known methods: {', '.join(METHODS)}") from None


def min_views(method: str) -> int:
    """Cameras a method needs to be trained: multi-view (PoE) methods fuse at least two. A trained
    model still acts with fewer (the missing-camera study masks views out of the fusion)."""
    return 2 if get_method(method).multi_view else 1


def method_config(method: str, config: AgentConfig | None = None) -> AgentConfig:
    """`config` with the method's row written into its world-model fields."""
    row = get_method(method)
    config = config or AgentConfig()
    world_model = dataclasses.replace(
        config.world_model, latent=row.latent, objective=row.objective, view_fusion=row.view_fusion
    )
    return dataclasses.replace(config, world_model=world_model)


def build_agent(
    method: str, num_views: int, action_dim: int, image_size: int = IMAGE_SIZE, config: AgentConfig | None = None
) -> Agent:
    if num_views < 1:
        raise UserError(f"num_views must be >= 1, got {num_views}")
    agent = Agent(method, num_views, action_dim, image_size, method_config(method, config))
    return agent.to(agent.config.device)
