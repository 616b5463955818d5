import pytest
import torch

from mvd_pipeline.models.behavior import Actor, ActorCritic, lambda_return
from mvd_pipeline.models.config import BehaviorConfig


def test_lambda_return_hand_computed():
    reward = torch.tensor([1.0, 2.0, 3.0])  # r_1, r_2, r_3
    value = torch.tensor([0.5, 1.0, 2.0])  # v(s_1), v(s_2), v(s_3)
    discount = torch.full((3,), 0.9)
    # R_2 = 3 + 0.9 * 2 = 4.8; R_1 = 2 + 0.9 (0.5 * 1 + 0.5 * 4.8) = 4.61;
    # R_0 = 1 + 0.9 (0.5 * 0.5 + 0.5 * 4.61) = 3.2995
    out = lambda_return(reward, value, discount, 0.5)
    torch.testing.assert_close(out, torch.tensor([3.2995, 4.61, 4.8]))


def test_lambda_return_limits():
    reward, value = torch.tensor([1.0, 2.0, 3.0]), torch.tensor([0.5, 1.0, 2.0])
    discount = torch.full((3,), 0.9)
    # lambda = 0: one-step TD targets
    torch.testing.assert_close(lambda_return(reward, value, discount, 0.0), reward + 0.9 * value)
    # lambda = 1: discounted sum bootstrapped with the last value
    mc0 = 1 + 0.9 * 2 + 0.81 * 3 + 0.729 * 2.0
    assert lambda_return(reward, value, discount, 1.0)[0].item() == pytest.approx(mc0)


def test_actor_log_prob_matches_torch_distributions():
    mean, std = torch.randn(5, 3), torch.rand(5, 3) + 0.2
    u = mean + std * torch.randn(5, 3)
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, std), [torch.distributions.TanhTransform()]
    )
    expected = dist.log_prob(torch.tanh(u)).sum(-1)
    torch.testing.assert_close(Actor.log_prob(u, mean, std), expected, atol=1e-3, rtol=1e-4)


def test_actions_lie_in_unit_box_and_start_at_init_std():
    actor = Actor(8, 3, BehaviorConfig(mlp_units=16, mlp_layers=1, actor_init_std=1.0, actor_min_std=0.1))
    feat = torch.randn(100, 8) * 10
    a = actor(feat)
    assert a.abs().max() <= 1.0
    torch.nn.init.zeros_(actor.net[-1].weight)
    torch.nn.init.zeros_(actor.net[-1].bias)
    torch.testing.assert_close(actor.dist(feat)[1], torch.ones(100, 3))


def test_target_critic_copies_every_n_updates():
    ac = ActorCritic(4, 1, BehaviorConfig(mlp_units=8, mlp_layers=1, target_update_every=3))

    def differs():
        return any((a != b).any() for a, b in zip(ac.critic.parameters(), ac.target_critic.parameters()))

    for step in range(7):
        with torch.no_grad():
            for p in ac.critic.parameters():
                p.add_(1.0)
        ac.update_target()  # copies when the count before the call is 0, 3, 6
        assert differs() == (step % 3 != 0), step
    assert int(ac.updates) == 7
