"""Actor-critic in imagination (Dreamer / DreamerV2).

From every posterior state of the batch (detached), imagine H steps with the prior and the actor,
predict rewards, and compute lambda-returns against a slowly updated target critic. The actor is
trained by backpropagating the returns through the (frozen) dynamics, optionally mixed with
REINFORCE, plus an entropy bonus; the critic regresses the returns. Both see feat = (h, z).

Time indexing (ours, explicit): s_0 is the start state, a_i ~ actor(s_i), s_{i+1} = prior(s_i, a_i),
and the reward of that transition is the reward head at s_{i+1} (the head predicts r_t, the reward
received on arriving at x_t; with several heads, their mean less reward_pessimism times their
spread). Returns for i = 0..H-1:
    R_i = r_{i+1} + gamma c_{i+1} [(1 - lambda) v(s_{i+1}) + lambda R_{i+1}],   R_H = v(s_H),
with c the predicted continuation (1 without a continuation head). Loss weights are the cumulative
discounts prod_{j<=i} gamma c_j (gamma^i without a head), as in DreamerV2.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from mvd_pipeline.models.config import BehaviorConfig
from mvd_pipeline.models.encoder import MLP


def lambda_return(reward: torch.Tensor, value: torch.Tensor, discount: torch.Tensor, lam: float) -> torch.Tensor:
    """reward, value, discount: (H, ...) for steps 1..H (r_{i+1}, v(s_{i+1}), gamma c_{i+1}).
    Returns R_0..R_{H-1} (H, ...), bootstrapped with R_H = value[-1]."""
    out = []
    last = value[-1]
    for i in reversed(range(reward.shape[0])):
        last = reward[i] + discount[i] * ((1.0 - lam) * value[i] + lam * last)
        out.append(last)
    return torch.stack(out[::-1])


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy (Dreamer v1's action distribution); actions lie in [-1, 1].

    std = softplus(raw + softplus^-1(init_std - min_std)) + min_std, so it starts at init_std. The
    entropy bonus uses the pre-tanh Gaussian's closed-form entropy (our choice: cheap and
    sample-free; the tanh correction only shifts it by the log-Jacobian).
    """

    def __init__(self, feat_dim: int, action_dim: int, config: BehaviorConfig):
        super().__init__()
        c = config
        self.net = MLP(feat_dim, c.mlp_units, c.mlp_layers, 2 * action_dim, c.act, c.norm)
        self.min_std = c.actor_min_std
        self.std_offset = float(torch.log(torch.expm1(torch.tensor(max(c.actor_init_std - c.actor_min_std, 1e-3)))))

    def dist(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, raw = self.net(feat).float().chunk(2, -1)
        mean = 5.0 * torch.tanh(mean / 5.0)  # keeps the pre-tanh mean out of tanh's flat tails
        return mean, F.softplus(raw + self.std_offset) + self.min_std

    def forward(self, feat: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        mean, std = self.dist(feat)
        return torch.tanh(mean if deterministic else mean + std * torch.randn_like(std))

    @staticmethod
    def log_prob(pre_tanh: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
        normal = -0.5 * ((pre_tanh - mean) / std).square() - torch.log(std) - 0.9189385332046727
        # log |d tanh(u) / du| = 2 (log 2 - u - softplus(-2u)), the numerically stable form
        jacobian = 2.0 * (0.6931471805599453 - pre_tanh - F.softplus(-2.0 * pre_tanh))
        return (normal - jacobian).sum(-1)

    @staticmethod
    def entropy(std: torch.Tensor) -> torch.Tensor:
        return (torch.log(std) + 1.4189385332046727).sum(-1)


class Critic(nn.Module):
    def __init__(self, feat_dim: int, config: BehaviorConfig):
        super().__init__()
        c = config
        self.net = MLP(feat_dim, c.mlp_units, c.mlp_layers, 1, c.act, c.norm)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return self.net(feat).squeeze(-1).float()


class ActorCritic(nn.Module):
    def __init__(self, feat_dim: int, action_dim: int, config: BehaviorConfig):
        super().__init__()
        self.config = config
        self.actor = Actor(feat_dim, action_dim, config)
        self.critic = Critic(feat_dim, config)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        # a tensor, so the count lives in state_dict (checkpoints) and the update needs no host sync
        self.register_buffer("updates", torch.zeros((), dtype=torch.long))

    def imagine(self, world_model, h: torch.Tensor, z: torch.Tensor, horizon: int):
        """Roll the prior forward with the actor. Returns feats (H+1, N, F) and per-step actor
        statistics (H, N, A): pre-tanh samples, means and stds."""
        feat = world_model.feat(h, z)
        feats, samples, means, stds = [feat], [], [], []
        for _ in range(horizon):
            mean, std = self.actor.dist(feat.detach())  # DreamerV2: the policy sees sg(feat)
            pre_tanh = mean + std * torch.randn_like(std)
            h, z = world_model.rssm.img_step(h, z, torch.tanh(pre_tanh))
            feat = world_model.feat(h, z)
            feats.append(feat)
            samples.append(pre_tanh)
            means.append(mean)
            stds.append(std)
        return torch.stack(feats), torch.stack(samples), torch.stack(means), torch.stack(stds)

    def loss(self, world_model, h: torch.Tensor, z: torch.Tensor, start_continue: torch.Tensor | None = None):
        """h, z: (N, ...) detached start states. Returns (actor_loss, critic_loss, metrics)."""
        c = self.config
        feats, pre_tanh, mean, std = self.imagine(world_model, h, z, c.horizon)
        rewards = world_model.reward_ensemble(feats[1:])  # (E, H, N): r_{i+1} from every head
        reward = rewards.mean(0)
        spread = rewards.std(0) if rewards.shape[0] > 1 else torch.zeros_like(reward)
        imagined = reward - c.reward_pessimism * spread
        if world_model.continue_head is not None:
            cont = torch.sigmoid(world_model.continue_head(feats[1:]).squeeze(-1).float())
        else:
            cont = torch.ones_like(reward)
        discount = c.discount * cont
        target_value = self.target_critic(feats)  # (H+1, N)
        returns = lambda_return(imagined, target_value[1:], discount, c.return_lambda)  # (H, N)
        first = torch.ones_like(discount[:1]) if start_continue is None else start_continue[None].float()
        weight = torch.cumprod(torch.cat([first, discount[:-1]], 0), 0).detach()  # (H, N)

        entropy = Actor.entropy(std)
        if c.reinforce_mix > 0:
            advantage = (returns - target_value[:-1]).detach()
            logp = Actor.log_prob(pre_tanh.detach(), mean, std)
            objective = c.reinforce_mix * logp * advantage + (1.0 - c.reinforce_mix) * returns
        else:
            objective = returns
        actor_loss = -(weight * (objective + c.actor_entropy * entropy)).mean()
        value = self.critic(feats[:-1].detach())
        critic_loss = (weight * 0.5 * (value - returns.detach()).square()).mean()
        metrics = {
            "actor_loss": actor_loss,
            "critic_loss": critic_loss,
            "actor_entropy": entropy.mean(),
            "imagined_reward": reward.mean(),
            "imagined_reward_spread": spread.mean(),
            "imagined_return": returns.mean(),
            "value": value.mean(),
        }
        return actor_loss, critic_loss, metrics

    @torch.no_grad()
    def update_target(self) -> None:
        """Every `target_update_every` updates move the target toward the critic by
        `target_update_fraction` (1: hard copy). Written as tensor ops: no host sync."""
        c = self.config
        due = (self.updates % c.target_update_every == 0).float()
        mix = due * c.target_update_fraction
        for target, source in zip(self.target_critic.parameters(), self.critic.parameters()):
            target.lerp_(source, mix)
        self.updates += 1
