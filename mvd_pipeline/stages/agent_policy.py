"""The trained agent behind the `Policy` interface: it filters the fused posterior online.

At every step the policy folds the new camera images and the previous action into the latent
state (`Agent.observe`, the PoE over the views present), then acts from that state. Cameras listed
as absent are dropped from the fusion by the view mask (PoE methods) or blacked out (stacked
baselines): one code path for the missing-camera study.
"""

from __future__ import annotations

import numpy as np
import torch

from mvd_pipeline.data.decode import to_square
from mvd_pipeline.envs.base import StepResult


class AgentPolicy:
    def __init__(
        self,
        agent,
        views: list[str],
        deterministic: bool = False,
        present: list[str] | None = None,
        exploration_noise: float = 0.0,
        record_reconstructions: bool = False,
        record_features: bool = False,
    ):
        self.agent = agent
        self.views = list(views)
        self.deterministic = deterministic
        self.exploration_noise = exploration_noise
        present = self.views if present is None else present
        self.view_mask = (
            None
            if set(present) == set(self.views)
            else torch.tensor([[v in present for v in self.views]], dtype=torch.bool)
        )
        self.record_reconstructions = record_reconstructions
        self.reconstructions: list[np.ndarray] = []  # (V, H, W, 3) uint8 per step, when recording
        # Opt-in: the filtered features (h, z) of every step of the current episode, (F,) float32 each
        # (for the linear state probe of `mvd eval`); feature t belongs to observation t.
        self.record_features = record_features
        self.features: list[np.ndarray] = []
        self._rng = np.random.default_rng(0)
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.state = self.agent.initial_state(1)
        self.prev_action = torch.zeros(1, self.agent.action_dim)
        self.is_first = torch.ones(1, dtype=torch.bool)
        self.reconstructions = []
        self.features = []
        self._rng = np.random.default_rng([seed, 0xAC7])

    def act(self, observation: StepResult) -> np.ndarray:
        # frames of another size are resized as the dataset cache resizes them (to_square keeps the rest)
        frames = [to_square(observation.images[v][None], self.agent.image_size)[0] for v in self.views]
        images = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2)
        self.state = self.agent.observe(self.state, images[None], self.prev_action, self.is_first, self.view_mask)
        action = self.agent.act(self.state, deterministic=self.deterministic).cpu()
        if self.record_features:
            feat = self.agent.world_model.feat(self.state["deter"], self.state["stoch"])
            self.features.append(feat[0].float().cpu().numpy())
        if self.record_reconstructions:
            picture = self.agent.decode(self.state)[0]  # (V, 3, H, W) in [0, 1]
            self.reconstructions.append((picture * 255).round().to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy())
        out = action[0].numpy().astype(np.float32)
        if self.exploration_noise > 0:
            out = np.clip(out + self._rng.normal(0, self.exploration_noise, out.shape), -1, 1).astype(np.float32)
        self.prev_action = torch.from_numpy(out)[None]  # the model conditions on what was executed
        self.is_first = torch.zeros(1, dtype=torch.bool)
        return out
