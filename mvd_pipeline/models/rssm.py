"""Recurrent state-space model with Gaussian or categorical latents and per-view posteriors.

    h_t = f(h_{t-1}, z_{t-1}, a_{t-1})          deterministic GRU state
    p(z_t | h_t)                                prior (transition predictor)
    q(z^v_t | h_t, e^v_t), v = 1..V             one posterior expert per view embedding
    q(z_t | .) = fuse(q(z^1_t), ..., q(z^V_t))  product of experts (fusion.py)

Stacked-channel methods have one expert (their encoder sees all views at once); PoE methods have V.
The posterior's embedding half (W_e e^v_t) is computed for all steps at once before the time loop;
only the part that needs h_t is inside it, and the priors are computed after it in one batch.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from mvd_pipeline.models.config import WorldModelConfig
from mvd_pipeline.models.encoder import MLP, activation
from mvd_pipeline.models.fusion import fuse_categorical_experts, fuse_gaussian_experts

Stats = tuple[torch.Tensor, ...]  # Gaussian: (mean, std); categorical: (probs,)


class GaussianLatent:
    """Diagonal Gaussian, std = softplus(raw) + min_std (Dreamer)."""

    def __init__(self, stoch: int, min_std: float):
        self.stoch, self.min_std = stoch, min_std
        self.raw_dim = 2 * stoch
        self.flat_dim = stoch

    def stats(self, raw: torch.Tensor) -> Stats:
        mean, std = raw.float().chunk(2, dim=-1)
        return mean, F.softplus(std) + self.min_std

    def fuse(self, stats: Stats, mask: torch.Tensor | None, check: bool = False) -> Stats:
        return fuse_gaussian_experts(stats[0], stats[1], mask, check=check)

    def sample(self, stats: Stats) -> torch.Tensor:
        mean, std = stats
        return mean + std * torch.randn_like(std)

    def mode(self, stats: Stats) -> torch.Tensor:
        return stats[0]

    def expectation(self, stats: Stats) -> torch.Tensor:
        return stats[0]

    def entropy(self, stats: Stats) -> torch.Tensor:
        """Differential entropy summed over dims, (...)."""
        return (torch.log(stats[1]) + 0.5 * (1.0 + 1.8378770664093453)).sum(-1)

    def kl(self, post: Stats, prior: Stats) -> torch.Tensor:
        (mq, sq), (mp, sp) = post, prior
        return (torch.log(sp / sq) + (sq**2 + (mq - mp) ** 2) / (2 * sp**2) - 0.5).sum(-1)

    def kl_loss(self, post: Stats, prior: Stats, free: float, balance: float):
        """Dreamer's free nats on the batch-mean KL; returns (loss, mean KL)."""
        kl = self.kl(post, prior).mean()
        return kl.clamp(min=free), kl

    @staticmethod
    def detach(stats: Stats) -> Stats:
        return tuple(s.detach() for s in stats)


class CategoricalLatent:
    """`stoch` categorical variables with `classes` classes, straight-through one-hot samples.

    probs = (1 - unimix) softmax(logits) + unimix / classes keeps every log-probability finite,
    which the KL and both fusion rules (mean, product) rely on.
    """

    def __init__(self, stoch: int, classes: int, unimix: float, fusion_rule: str = "mean"):
        self.stoch, self.classes, self.unimix, self.fusion_rule = stoch, classes, unimix, fusion_rule
        self.raw_dim = stoch * classes
        self.flat_dim = stoch * classes

    def stats(self, raw: torch.Tensor) -> Stats:
        logits = raw.float().unflatten(-1, (self.stoch, self.classes))
        probs = torch.softmax(logits, dim=-1)
        if self.unimix > 0:
            probs = (1.0 - self.unimix) * probs + self.unimix / self.classes
        return (probs,)

    def fuse(self, stats: Stats, mask: torch.Tensor | None, check: bool = False) -> Stats:
        return (fuse_categorical_experts(stats[0], mask, check=check, rule=self.fusion_rule),)

    def sample(self, stats: Stats) -> torch.Tensor:
        probs = stats[0]
        # Gumbel-max, one vectorised draw per variable, then the straight-through estimator. 2.5x faster
        # than torch.distributions.OneHotCategorical(probs).sample() at (512, 32, 32): 6.3 vs 15.8 ms.
        # Both inner clamps bound a positive quantity: u in (0, 1], then -log(u) > 0.
        uniform = torch.rand_like(probs).clamp_(min=1e-20)
        gumbel = -torch.log((-torch.log(uniform)).clamp_(min=1e-20))
        index = (torch.log(probs) + gumbel).argmax(-1)
        onehot = F.one_hot(index, self.classes).to(probs.dtype)
        return (onehot + probs - probs.detach()).flatten(-2)

    def mode(self, stats: Stats) -> torch.Tensor:
        probs = stats[0]
        onehot = F.one_hot(probs.argmax(-1), self.classes).to(probs.dtype)
        return (onehot + probs - probs.detach()).flatten(-2)

    def expectation(self, stats: Stats) -> torch.Tensor:
        """E[one-hot] = the class probabilities, flattened like a sample."""
        return stats[0].flatten(-2)

    def entropy(self, stats: Stats) -> torch.Tensor:
        probs = stats[0]
        return -(probs * torch.log(probs)).sum((-2, -1))

    def kl(self, post: Stats, prior: Stats) -> torch.Tensor:
        q, p = post[0], prior[0]
        return (q * (torch.log(q) - torch.log(p))).sum((-2, -1))

    def kl_loss(self, post: Stats, prior: Stats, free: float, balance: float):
        """DreamerV2 KL balancing: balance * KL(sg(q) || p) + (1 - balance) * KL(q || sg(p)),
        each with free nats on its batch mean; returns (loss, mean KL)."""
        lhs = self.kl(self.detach(post), prior).mean()
        rhs = self.kl(post, self.detach(prior)).mean()
        loss = balance * lhs.clamp(min=free) + (1.0 - balance) * rhs.clamp(min=free)
        return loss, rhs.detach()

    @staticmethod
    def detach(stats: Stats) -> Stats:
        return tuple(s.detach() for s in stats)


def make_latent(config: WorldModelConfig) -> GaussianLatent | CategoricalLatent:
    if config.latent == "gaussian":
        return GaussianLatent(config.stoch, config.min_std)
    if config.latent == "categorical":
        return CategoricalLatent(config.stoch, config.classes, config.unimix, config.categorical_fusion)
    raise ValueError(f"unknown latent {config.latent!r}")


class GRUCell(nn.Module):
    """GRU with LayerNorm on the gate pre-activations and update bias -1 (DreamerV2)."""

    def __init__(self, inp: int, size: int, norm: bool):
        super().__init__()
        self.linear = nn.Linear(inp + size, 3 * size, bias=not norm)
        self.norm = nn.LayerNorm(3 * size, eps=1e-3) if norm else nn.Identity()

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        parts = self.norm(self.linear(torch.cat([x, h.to(x.dtype)], -1))).float()
        reset, cand, update = parts.chunk(3, -1)
        cand = torch.tanh(torch.sigmoid(reset) * cand)
        update = torch.sigmoid(update - 1.0)
        return update * cand + (1.0 - update) * h  # h stays float32 under autocast


class RSSM(nn.Module):
    def __init__(self, config: WorldModelConfig, embed_dim: int, action_dim: int):
        super().__init__()
        c = config
        self.latent = make_latent(c)
        self.deter = c.deter
        self.stoch_dim = self.latent.flat_dim
        self.feat_dim = c.deter + self.stoch_dim
        self.img_in = MLP(self.stoch_dim + action_dim, c.hidden, 1, None, c.act, c.norm)
        self.gru = GRUCell(c.hidden, c.deter, norm=True)  # DreamerV2's GRU always normalises its gates
        self.prior_net = MLP(c.deter, c.hidden, 1, self.latent.raw_dim, c.act, c.norm)
        # Posterior layer split as W_h h + W_e e so the W_e e half runs batched outside the loop.
        self.post_h = nn.Linear(c.deter, c.hidden, bias=False)
        self.post_e = nn.Linear(embed_dim, c.hidden)
        post_out: list[nn.Module] = [nn.LayerNorm(c.hidden, eps=1e-3)] if c.norm else []
        self.post_out = nn.Sequential(*post_out, activation(c.act), nn.Linear(c.hidden, self.latent.raw_dim))
        self.obs_step = self._obs_step
        self.img_step = self._img_step

    def enable_compile(self) -> None:
        self.obs_step = torch.compile(self._obs_step, dynamic=False)
        self.img_step = torch.compile(self._img_step, dynamic=False)

    def initial(self, batch: int, device) -> tuple[torch.Tensor, torch.Tensor]:
        return (torch.zeros(batch, self.deter, device=device), torch.zeros(batch, self.stoch_dim, device=device))

    def _img_step(self, h, z, action):
        """One prior step: (h_{t-1}, z_{t-1}, a_{t-1}) -> (h_t, z_t ~ p(z_t | h_t))."""
        h = self.gru(self.img_in(torch.cat([z, action], -1)), h)
        stats = self.latent.stats(self.prior_net(h))
        return h, self.latent.sample(stats)

    def _obs_step(self, h, z, action, keep, embed_proj, mask, sample: bool = True):
        """One filtering step. keep (B, 1) = 1 - is_first resets the state at episode starts;
        embed_proj (B, E, hidden) = W_e e for each of the E experts; mask (B, E) or None."""
        h, z, action = h * keep, z * keep, action * keep
        h = self.gru(self.img_in(torch.cat([z, action], -1)), h)
        raw = self.post_out(self.post_h(h).unsqueeze(1) + embed_proj)
        stats = self.latent.stats(raw)  # per expert: (B, E, ...)
        if embed_proj.shape[1] > 1 or mask is not None:
            stats = self.latent.fuse(stats, mask)
        else:
            stats = tuple(s.squeeze(1) for s in stats)
        return h, self.latent.sample(stats) if sample else self.latent.mode(stats), stats

    def observe(self, embed, action, is_first, mask=None, state=None, sample: bool = True):
        """Filter a sequence. embed (B, T, E, D), action (B, T, A) = a_{t-1}, is_first (B, T),
        mask (B, T, E) or None; sample=False filters with the posterior modes (for evaluation).
        Returns h (B, T, deter), z (B, T, stoch), posterior and prior stats."""
        b, t = embed.shape[:2]
        h, z = state if state is not None else self.initial(b, embed.device)
        embed_proj = self.post_e(embed)  # all steps and experts at once
        keep = (~is_first).to(h.dtype).unsqueeze(-1)
        hs, zs, posts = [], [], []
        for i in range(t):
            m = None if mask is None else mask[:, i]
            if sample:
                h, z, stats = self.obs_step(h, z, action[:, i], keep[:, i], embed_proj[:, i], m)
            else:
                h, z, stats = self._obs_step(h, z, action[:, i], keep[:, i], embed_proj[:, i], m, False)
            hs.append(h)
            zs.append(z)
            posts.append(stats)
        hs, zs = torch.stack(hs, 1), torch.stack(zs, 1)
        post = tuple(torch.stack(parts, 1) for parts in zip(*posts))
        prior = self.latent.stats(self.prior_net(hs))
        return hs, zs, post, prior

    def expert_posteriors(self, h, embed) -> Stats:
        """Every expert's own posterior before fusion, batched over steps: h (B, T, deter), embed
        (B, T, E, D) -> stats (B, T, E, ...). The posterior depends on h_t and e_t only, so this equals
        what the filtering loop computed step by step."""
        raw = self.post_out(self.post_h(h).unsqueeze(2) + self.post_e(embed))
        return self.latent.stats(raw)

    def imagine(self, h, z, actions):
        """Open-loop prior rollout with given actions (B, H, A): h (B, H, deter), z (B, H, stoch)."""
        hs, zs = [], []
        for i in range(actions.shape[1]):
            h, z = self.img_step(h, z, actions[:, i])
            hs.append(h)
            zs.append(z)
        return torch.stack(hs, 1), torch.stack(zs, 1)
