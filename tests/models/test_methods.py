import dataclasses
import json
import math

import pytest
import torch
from helpers_models import random_batch, tiny_config

from mvd_pipeline.errors import UserError
from mvd_pipeline.models import METHODS, Learner, build_agent

METHOD_NAMES = list(METHODS)


def test_table_has_the_six_methods_in_the_papers_column_order():
    assert METHOD_NAMES == ["mvdreaming", "mvdreamingv2", "dreamer", "dreamerv2", "dreaming", "dreamingv2"]
    assert [name for name, m in METHODS.items() if m.multi_view] == ["mvdreaming", "mvdreamingv2"]


def test_unknown_method_lists_the_known_ones():
    with pytest.raises(UserError) as err:
        build_agent("dreamerv9", 2, 2, 16, tiny_config())
    message = str(err.value)
    assert "\n" not in message and "dreamerv9" in message
    assert all(name in message for name in METHOD_NAMES)


@pytest.mark.parametrize("method", METHOD_NAMES)
@pytest.mark.parametrize("views", [1, 2, 3])
def test_shapes_and_a_full_update(method, views):
    torch.manual_seed(0)
    config = tiny_config()
    agent = build_agent(method, views, 2, 16, config)
    learner = Learner(agent)
    batch = random_batch(v=views, mask=views > 1)
    metrics = learner.update(batch)
    expected = {
        "kl",
        "kl_loss",
        "reward_loss",
        "model_loss",
        "decoder_loss",
        "actor_loss",
        "critic_loss",
        "actor_entropy",
    }
    if "dreaming" in method:
        expected |= {"nce", "nce_accuracy", "nce_overshoot"}
    else:
        expected |= {"image_loss"}
    assert expected <= set(metrics)
    assert all(math.isfinite(v) for v in metrics.values()), metrics

    state = agent.initial_state(2)
    deter, stoch, classes = config.world_model.deter, config.world_model.stoch, config.world_model.classes
    assert state["deter"].shape == (2, deter)
    stoch = stoch if METHODS[method].latent == "gaussian" else stoch * classes
    assert state["stoch"].shape == (2, stoch)
    mask = batch["view_mask"][:, 0] if views > 1 else None
    state = agent.observe(state, batch["images"][:, 0], batch["action"][:, 0], batch["is_first"][:, 0], mask)
    action = agent.act(state, deterministic=False)
    assert action.shape == (2, 2) and action.abs().max() <= 1
    assert agent.act(state, deterministic=True).shape == (2, 2)
    pictures = agent.decode(state)
    assert pictures.shape == (2, views, 3, 16, 16) and 0 <= pictures.min() and pictures.max() <= 1
    imagined = agent.imagine(state, torch.zeros(2, 5, 2))
    assert imagined["deter"].shape == (2, 5, deter)
    prediction = agent.open_loop_prediction(batch, context=2)
    assert prediction["model"].shape == prediction["truth"].shape == (2, 4, views, 3, 16, 16)


@pytest.mark.parametrize("method", ["mvdreaming", "mvdreamingv2"])
def test_poe_leaves_a_masked_camera_out(method):
    torch.manual_seed(0)
    agent = build_agent(method, 2, 2, 16, tiny_config())
    batch = random_batch(v=2)
    images = batch["images"][:, 0]
    other = images.clone()
    other[:, 1] = 255 - other[:, 1]
    mask = torch.tensor([[True, False], [True, False]])
    first = torch.ones(2, dtype=torch.bool)
    wm = agent.world_model

    def posterior(images, mask):  # the fused posterior's statistics after one filtering step
        h, z = wm.rssm.initial(2, "cpu")
        embed = wm.rssm.post_e(wm.encoder(wm.encoder_input(images, mask)).reshape(2, 2, -1))
        return wm.rssm._obs_step(h, z, torch.zeros(2, 2), torch.zeros(2, 1), embed, mask, sample=False)[2]

    a, b, c = posterior(images, mask), posterior(other, mask), posterior(other, None)
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a[0], c[0])
    a = agent.observe(agent.initial_state(2), images, torch.zeros(2, 2), first, mask, sample=False)
    b = agent.observe(agent.initial_state(2), other, torch.zeros(2, 2), first, mask, sample=False)
    torch.testing.assert_close(a, b)
    with pytest.raises(UserError):
        agent.observe(
            agent.initial_state(2), images, torch.zeros(2, 2), first, torch.tensor([[True, False], [False, False]])
        )
    with pytest.raises(UserError):
        Learner(agent).update(dict(batch, view_mask=torch.zeros(2, 4, 2, dtype=torch.bool)))


@pytest.mark.parametrize("method", ["dreamingv2", "mvdreaming"])
def test_detached_decoder_leaves_world_model_gradients_unchanged(method):
    agent = build_agent(method, 2, 2, 16, tiny_config())
    wm = agent.world_model
    batch = random_batch(v=2)

    def grads(probe: bool):
        wm.zero_grad(set_to_none=True)
        torch.manual_seed(7)
        loss, *_ = wm.loss(batch, probe_decoder=probe)
        loss.backward()
        return {n: None if p.grad is None else p.grad.clone() for n, p in wm.named_parameters()}

    with_probe, without = grads(True), grads(False)
    for name, g in with_probe.items():
        if name.startswith("decoder."):
            assert g is not None and g.abs().sum() > 0, name
            assert without[name] is None
        else:
            torch.testing.assert_close(g, without[name], msg=name)


def test_reconstruction_decoder_trains_the_model():
    agent = build_agent("dreamerv2", 1, 2, 16, tiny_config())
    loss, metrics, *_ = agent.world_model.loss(random_batch(v=1))
    loss.backward()
    assert agent.world_model.encoder.net[0].weight.grad.abs().sum() > 0
    assert agent.world_model.rssm.gru.linear.weight.grad.abs().sum() > 0


def test_behavior_step_trains_only_actor_and_critic():
    torch.manual_seed(0)
    agent = build_agent("mvdreamingv2", 2, 2, 16, tiny_config())
    learner = Learner(agent)
    start, _ = learner.train_world_model(random_batch(v=2))
    before = {n: p.clone() for n, p in agent.world_model.named_parameters()}
    actor_before = [p.clone() for p in agent.behavior.actor.parameters()]
    learner.train_behavior(start)
    for n, p in agent.world_model.named_parameters():
        torch.testing.assert_close(p, before[n])
    assert any((a != b).any() for a, b in zip(actor_before, agent.behavior.actor.parameters()))


def test_bf16_update_runs_on_cpu(monkeypatch):
    import mvd_pipeline.models.agent as agent_module

    monkeypatch.setattr(agent_module, "native_bf16", lambda device_type: True)  # as on an AMX CPU
    torch.manual_seed(0)
    agent = build_agent("mvdreamingv2", 2, 2, 16, tiny_config(bf16=True))
    with agent.autocast():
        assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.bfloat16
    metrics = Learner(agent).update(random_batch(v=2, mask=True))
    assert all(math.isfinite(v) for v in metrics.values())


def test_bf16_is_fp32_where_the_device_would_emulate_it(monkeypatch):
    import mvd_pipeline.models.agent as agent_module
    from mvd_pipeline.stages.common import precision_note

    monkeypatch.setattr(agent_module, "native_bf16", lambda device_type: False)
    agent = build_agent("mvdreamingv2", 2, 2, 16, tiny_config(bf16=True))
    with agent.autocast():
        assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.float32
    assert "no native bf16, so fp32" in precision_note(agent)
    assert precision_note(build_agent("mvdreamingv2", 2, 2, 16, tiny_config())) == ""


def test_checkpoint_state_is_tensors_and_json():
    from safetensors.torch import load_file, save_file

    agent = build_agent("mvdreaming", 2, 3, 16, tiny_config())
    learner = Learner(agent)
    learner.update(random_batch(v=2, a=3))
    tensors = agent.state_dict()
    assert all(isinstance(t, torch.Tensor) for t in tensors.values())
    import os
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        save_file(tensors, os.path.join(d, "agent.safetensors"))
        loaded = load_file(os.path.join(d, "agent.safetensors"))
    description = json.loads(json.dumps(agent.describe()))
    assert description["method"] == "mvdreaming"
    from mvd_pipeline.models import agent_config_from_dict

    config = agent_config_from_dict(description["config"])
    assert config == agent.config
    again = build_agent(
        description["method"], description["num_views"], description["action_dim"], description["image_size"], config
    )
    again.load_state_dict(loaded)
    for name, t in again.state_dict().items():
        torch.testing.assert_close(t, tensors[name])
    opt = learner.state_dict()["optimizers"]["model"]
    json.dumps(opt["param_groups"])  # hyper-parameters are plain values
    assert all(isinstance(v, torch.Tensor) for s in opt["state"].values() for v in s.values())


def test_config_is_replace_friendly():
    config = tiny_config()
    changed = dataclasses.replace(config, world_model=dataclasses.replace(config.world_model, deter=16))
    agent = build_agent("dreamer", 1, 2, 16, changed)
    assert agent.world_model.rssm.deter == 16
    assert agent.config.world_model.latent == "gaussian"


def test_continuation_head_weights_terminal_starts():
    config = tiny_config()
    config = dataclasses.replace(config, world_model=dataclasses.replace(config.world_model, continue_head=True))
    agent = build_agent("dreamer", 1, 2, 16, config)
    batch = random_batch(v=1)
    batch["is_terminal"] = torch.zeros(2, 4, dtype=torch.bool)
    batch["is_terminal"][:, -1] = True
    metrics = Learner(agent).update(batch)
    assert math.isfinite(metrics["continue_loss"])


def _overshooting_model(k: int):
    config = tiny_config()
    config = dataclasses.replace(config, world_model=dataclasses.replace(config.world_model, reward_overshooting=k))
    return build_agent("mvdreamingv2", 2, 2, 16, config).world_model


def test_reward_overshooting_leaves_out_windows_that_cross_an_episode_start():
    wm = _overshooting_model(2)
    batch = random_batch(t=6, v=2)
    batch["is_first"][:, 3] = True  # a new episode at t = 3: its reward follows from no earlier state

    def overshot(reward_at: int | None) -> float:
        b = {**batch, "reward": batch["reward"].clone()}
        if reward_at is not None:
            b["reward"][:, reward_at] += 5.0
        torch.manual_seed(3)
        with torch.no_grad():
            return float(wm.loss(b)[1]["reward_loss_overshoot"])

    base = overshot(None)
    assert overshot(3) == base  # reached from t = 1 or 2 only, across the start
    assert overshot(0) == base  # no state before the first
    assert overshot(4) != base  # reached from t = 3 (k = 1) within the episode


def test_reward_overshooting_trains_the_prior_which_the_one_step_reward_loss_cannot():
    torch.manual_seed(0)
    wm = _overshooting_model(3)
    loss, metrics, *_ = wm.loss(random_batch(t=6, v=2))
    prior = list(wm.rssm.prior_net.parameters())
    one_step = torch.autograd.grad(metrics["reward_loss"], prior, allow_unused=True)
    assert all(g is None or g.abs().sum() == 0 for g in one_step)
    overshot = torch.autograd.grad(metrics["reward_loss_overshoot"], prior)
    assert sum(g.abs().sum() for g in overshot) > 0
    assert "reward_loss_overshoot" not in _overshooting_model(0).loss(random_batch(t=6, v=2))[1]
    with pytest.raises(UserError, match="reward_overshooting"):
        _overshooting_model(-1)


def test_view_dropout_mask_is_never_empty_and_respects_missing_cameras():
    config = tiny_config()
    config = dataclasses.replace(config, world_model=dataclasses.replace(config.world_model, view_dropout=0.9))
    wm = build_agent("mvdreamingv2", 3, 2, 16, config).world_model
    present = torch.rand(64, 5, 3) > 0.5
    present[..., 2] = True
    mask = wm.dropout_mask(present, 64, 5, "cpu")
    assert mask.any(-1).all()
    assert not (mask & ~present).any()  # never adds a missing camera
    assert (mask.sum(-1) < present.sum(-1)).any()  # and does drop some


@pytest.mark.parametrize("method", ["dreamingv2", "mvdreaming"])
def test_detached_decoder_never_rescales_the_model_gradient_when_clipping(method):
    """The picture decoder has its own optimiser and clipping: with a clip that binds, the model's
    clipped gradient is the same with and without the decoder, and both norms are logged."""

    def clipped(probe: bool):
        torch.manual_seed(3)
        config = tiny_config()
        config.world_model.grad_clip = 1e-3  # binds for both parameter sets
        config.world_model.probe_decoder = probe
        learner = Learner(build_agent(method, 2, 2, 16, config))
        torch.manual_seed(7)
        _, metrics = learner.train_world_model(random_batch(v=2))
        return {
            n: p.grad.clone()
            for n, p in learner.agent.world_model.named_parameters()
            if p.grad is not None and not n.startswith("decoder.")
        }, metrics

    with_probe, metrics = clipped(True)
    without, metrics_without = clipped(False)
    assert metrics["decoder_grad_norm"] > 1e-3 and metrics["model_grad_norm"] > 1e-3
    assert "decoder_grad_norm" not in metrics_without
    assert with_probe.keys() == without.keys()
    for name, grad in with_probe.items():
        torch.testing.assert_close(grad, without[name], msg=name)
    total = torch.cat([g.flatten() for g in with_probe.values()]).norm()
    torch.testing.assert_close(total, torch.tensor(1e-3), rtol=1e-3, atol=0)
