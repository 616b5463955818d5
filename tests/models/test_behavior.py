import dataclasses

import pytest
import torch
from helpers_models import tiny_config

from mvd_pipeline.models import build_agent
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


def _reward_ensemble_model(heads: int, pessimism: float = 0.0):
    config = tiny_config()
    config = dataclasses.replace(
        config,
        world_model=dataclasses.replace(config.world_model, reward_heads=heads),
        behavior=dataclasses.replace(config.behavior, reward_pessimism=pessimism),
    )
    return build_agent("mvdreamingv2", 2, 2, 16, config)


def test_reward_heads_agree_where_the_data_was_and_spread_apart_off_it():
    torch.manual_seed(0)
    wm = _reward_ensemble_model(heads=4).world_model

    def states(n, scale=1.0, offset=0.0):
        feat = torch.randn(n, wm.feat_dim) * scale + offset
        return feat, torch.sigmoid(feat[:, :4].sum(-1))

    feat, reward = states(2048)
    opt = torch.optim.Adam(wm.parameters(), lr=3e-3)
    for _ in range(300):
        opt.zero_grad()
        (wm.reward_ensemble(feat) - reward).square().mean().backward()
        opt.step()
    held_out, held_out_reward = states(512)
    with torch.no_grad():
        near = wm.reward_ensemble(held_out)
        far = wm.reward_ensemble(states(512, scale=4.0, offset=3.0)[0])
        torch.testing.assert_close(wm.reward(held_out), near.mean(0))
    assert (near.mean(0) - held_out_reward).abs().mean() < 0.15  # the heads learned the data
    assert near.std(0).mean() < 0.3 * far.std(0).mean()  # measured 0.06 against 0.37


def test_reward_pessimism_takes_the_heads_spread_off_every_imagined_return():
    agent = _reward_ensemble_model(heads=3)
    h, z = agent.world_model.rssm.initial(32, torch.device("cpu"))
    h, z = h + torch.randn_like(h), z  # start states that differ
    metrics = {}
    for pessimism in (0.0, 2.0):
        agent.behavior.config = dataclasses.replace(agent.behavior.config, reward_pessimism=pessimism)
        torch.manual_seed(1)  # the same imagined trajectories
        metrics[pessimism] = agent.behavior.loss(agent.world_model, h, z)[2]
    spread = metrics[2.0]["imagined_reward_spread"]
    assert spread > 0
    torch.testing.assert_close(metrics[0.0]["imagined_reward"], metrics[2.0]["imagined_reward"])
    # R_i holds r_{i+1} with weight 1 and later rewards with positive weights, so the penalty takes at
    # least 2 * spread off the mean return.
    drop = metrics[0.0]["imagined_return"] - metrics[2.0]["imagined_return"]
    assert drop >= 2.0 * spread - 1e-5


def test_reward_pessimism_without_an_ensemble_is_refused_and_one_head_keeps_its_checkpoint_names():
    from mvd_pipeline.errors import UserError

    with pytest.raises(UserError, match="world_model.reward_heads"):
        _reward_ensemble_model(heads=1, pessimism=1.0)
    with pytest.raises(UserError, match="at least 1"):
        _reward_ensemble_model(heads=0)
    names = [k for k in _reward_ensemble_model(heads=1).state_dict() if "reward" in k]
    assert names and all(k.startswith("world_model.reward_head.") for k in names)
