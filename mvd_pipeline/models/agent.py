"""The agent (world model + actor-critic, one nn.Module) and the learner that updates it.

Acting (finetune / eval), one environment step at a time:

    state = agent.initial_state(num_envs)
    state = agent.observe(state, images, prev_action, is_first, view_mask)   # filter with fused views
    action = agent.act(state, deterministic=False)                          # (B, A) in [-1, 1]
    pictures = agent.decode(state)                                           # (B, V, 3, H, W) in [0, 1]

Training: `Learner(agent).update(batch) -> dict[str, float]`. The learner owns the Adam
optimisers (model; the picture decoder of decoder-free methods; actor; critic); `Learner.state_dict()`
holds only the agent's and the optimisers' own state dicts
(tensors, numbers and lists), so a checkpoint stage can write the tensors with safetensors and the
rest as JSON.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools

import torch
from torch import nn

from mvd_pipeline.errors import UserError
from mvd_pipeline.models.behavior import ActorCritic
from mvd_pipeline.models.config import AgentConfig
from mvd_pipeline.models.fusion import check_view_mask
from mvd_pipeline.models.init import initialise
from mvd_pipeline.models.memory import keep_freed_memory
from mvd_pipeline.models.world_model import WorldModel

State = dict[str, torch.Tensor]  # {"deter": (B, deter), "stoch": (B, stoch)}


@functools.cache
def native_bf16(device_type: str) -> bool:
    """Whether `device_type` computes bf16 in hardware: CUDA with bf16, a CPU with AMX-BF16 or
    AVX512-BF16. Elsewhere bf16 is emulated and slower than fp32 (README, Recipes)."""
    if device_type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device_type == "cpu":
        capabilities = torch.cpu.get_capabilities() if hasattr(torch.cpu, "get_capabilities") else {}
        return bool(capabilities.get("amx_bf16") or capabilities.get("avx512_bf16"))
    return False


class Agent(nn.Module):
    def __init__(self, method: str, num_views: int, action_dim: int, image_size: int, config: AgentConfig):
        super().__init__()
        self.method, self.num_views, self.action_dim, self.image_size = method, num_views, action_dim, image_size
        self.config = config
        if config.behavior.reward_pessimism > 0 and config.world_model.reward_heads < 2:
            raise UserError(
                f"behavior.reward_pessimism = {config.behavior.reward_pessimism} reads the spread of the reward "
                f"heads, but world_model.reward_heads is {config.world_model.reward_heads}: set it to 2 or more"
            )
        self.world_model = WorldModel(config.world_model, num_views, action_dim, image_size)
        self.behavior = ActorCritic(self.world_model.feat_dim, action_dim, config.behavior)
        initialise(self, config.init)
        self.behavior.target_critic.load_state_dict(self.behavior.critic.state_dict())  # it starts as the critic
        self.world_model.reset_target_encoder()  # and the NCE's target encoder as the encoder

    def describe(self) -> dict:
        """Plain-typed description: `build_agent(**{k: d[k] for k in ...})` rebuilds the same shapes."""
        return {
            "method": self.method,
            "num_views": self.num_views,
            "action_dim": self.action_dim,
            "image_size": self.image_size,
            "config": dataclasses.asdict(self.config),
        }

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    @property
    def bf16(self) -> bool:
        """agent.bf16 asks for bf16 autocast; it is used only where the device computes bf16 natively."""
        return self.config.bf16 and native_bf16(self.device.type)

    def autocast(self):
        if not self.bf16:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=torch.bfloat16)

    # ----- acting -----

    def initial_state(self, batch_size: int) -> State:
        h, z = self.world_model.rssm.initial(batch_size, self.device)
        return {"deter": h, "stoch": z}

    @torch.no_grad()
    def observe(
        self,
        state: State,
        images: torch.Tensor,
        prev_action: torch.Tensor,
        is_first: torch.Tensor,
        view_mask: torch.Tensor | None = None,
        sample: bool = True,
    ) -> State:
        """One filtering step with the fused views. images (B, V, 3, H, W) uint8; prev_action (B, A)
        is the action that led to these images; is_first (B,) resets the state; view_mask (B, V)."""
        wm = self.world_model
        device = self.device
        images = images.to(device)
        is_first = is_first.to(device).bool()
        mask = None
        if view_mask is not None:
            view_mask = view_mask.to(device).bool()
            check_view_mask(view_mask)
            mask = wm.expert_mask(view_mask)
        with self.autocast():
            x = wm.encoder_input(images, view_mask)
            embed = wm.encoder(x).reshape(images.shape[0], wm.experts, -1)
            keep = (~is_first).float().unsqueeze(-1)
            h, z = state["deter"], state["stoch"]
            h, z, _ = wm.rssm._obs_step(h, z, prev_action.to(device).float(), keep, wm.rssm.post_e(embed), mask, sample)
        return {"deter": h.float(), "stoch": z.float()}

    @torch.no_grad()
    def act(self, state: State, deterministic: bool = False) -> torch.Tensor:
        with self.autocast():
            feat = self.world_model.feat(state["deter"], state["stoch"])
            return self.behavior.actor(feat, deterministic).float()

    @torch.no_grad()
    def decode(self, state: State) -> torch.Tensor:
        """The (fused) latent drawn as one image per view: (..., V, 3, H, W) float in [0, 1]."""
        with self.autocast():
            return self.world_model.decode(self.world_model.feat(state["deter"], state["stoch"])).float()

    @torch.no_grad()
    def imagine(self, state: State, actions: torch.Tensor) -> State:
        """Open-loop prior rollout from `state` with actions (B, H, A): states (B, H, ...)."""
        with self.autocast():
            h, z = self.world_model.rssm.imagine(state["deter"], state["stoch"], actions.to(self.device).float())
        return {"deter": h.float(), "stoch": z.float()}

    @torch.no_grad()
    def open_loop_prediction(self, batch: dict, context: int = 5) -> dict[str, torch.Tensor]:
        """Filter the first `context` steps of each sequence, then imagine the rest with the batch's
        actions. Returns {"truth", "model"} (B, T, V, 3, H, W) float in [0, 1]: model = posterior
        reconstructions for t < context, open-loop predictions after."""
        wm = self.world_model
        images = batch["images"].to(self.device)
        b, t = images.shape[:2]
        action = batch["action"].to(self.device).float()
        is_first = batch["is_first"].to(self.device).bool()
        view_mask = batch.get("view_mask")
        view_mask = None if view_mask is None else view_mask.to(self.device).bool()
        with self.autocast():
            x = wm.encoder_input(images[:, :context], None if view_mask is None else view_mask[:, :context])
            embed = wm.encoder(x).reshape(b, context, wm.experts, -1)
            mask = wm.expert_mask(None if view_mask is None else view_mask[:, :context])
            h, z, post, _ = wm.rssm.observe(embed, action[:, :context], is_first[:, :context], mask)
            feat = wm.feat(h, z)
            if t > context:
                h2, z2 = wm.rssm.imagine(h[:, -1], z[:, -1], action[:, context:])
                feat = torch.cat([feat, wm.feat(h2, z2)], 1)
            model = wm.decode(feat).float()
        truth = images.float() / 255.0
        return {"truth": truth, "model": model}


class Learner:
    """Owns the optimisers and performs one full update: world model, then actor-critic.

    No host-device syncs inside: metrics stay 0-d tensors and are converted once at the end of
    `update`. `train_world_model` and `train_behavior` are public so a benchmark can time the split.
    """

    def __init__(self, agent: Agent):
        self.agent = agent
        if agent.device.type == "cpu":
            keep_freed_memory()  # updates reuse their freed activations, not fresh pages (models/memory.py)
        cfg = agent.config
        wm, bh = cfg.world_model, cfg.behavior
        world_model = agent.world_model
        # A decoder-free method's picture decoder trains on detached states: it gets its own optimiser
        # and clipping, so its (much larger) gradient never rescales the model's.
        probe = world_model.contrastive
        self.decoder_params = list(world_model.decoder.parameters()) if probe else []
        decoder_ids = {id(p) for p in self.decoder_params}
        # (a target encoder's copies have no gradient: they follow the encoder, update_target_encoder)
        self.model_params = [p for p in world_model.parameters() if id(p) not in decoder_ids and p.requires_grad]
        self.actor_params = list(agent.behavior.actor.parameters())
        self.critic_params = list(agent.behavior.critic.parameters())
        self.optimizers = {
            "model": _adam(self.model_params, wm.lr, wm.eps, wm.weight_decay),
            "actor": _adam(self.actor_params, bh.actor_lr, bh.eps, bh.weight_decay),
            "critic": _adam(self.critic_params, bh.critic_lr, bh.eps, bh.weight_decay),
        }
        if probe:
            self.optimizers["decoder"] = _adam(self.decoder_params, wm.lr, wm.eps, wm.weight_decay)
        if cfg.compile:
            agent.world_model.enable_compile()
        # Called with each optimiser's parameters between backward and clipping; data-parallel
        # training sets it to an all-reduce that averages the gradients over processes.
        self.gradient_sync = None
        self.world_model_updates = 0  # this learner's own count (the picture decoder's schedule)

    def _sync(self, params) -> None:
        if self.gradient_sync is not None:
            self.gradient_sync(params)

    def train_world_model(self, batch: dict):
        agent, wm_cfg = self.agent, self.agent.config.world_model
        opt = self.optimizers["model"]
        opt.zero_grad(set_to_none=True)
        draw = self.world_model_updates % max(1, wm_cfg.probe_decoder_every) == 0  # first update, then every n-th
        self.world_model_updates += 1
        with agent.autocast():
            loss, metrics, h, z = agent.world_model.loss(batch, None if draw else False)
        if "decoder" in self.optimizers:
            self.optimizers["decoder"].zero_grad(set_to_none=True)
        loss.backward()  # one pass: the decoder's input is detached, so its gradient stays its own
        self._sync(self.model_params + self.decoder_params)
        metrics["model_grad_norm"] = torch.nn.utils.clip_grad_norm_(self.model_params, wm_cfg.grad_clip)
        opt.step()
        agent.world_model.update_target_encoder()
        if "decoder" in self.optimizers and any(p.grad is not None for p in self.decoder_params):
            metrics["decoder_grad_norm"] = torch.nn.utils.clip_grad_norm_(self.decoder_params, wm_cfg.grad_clip)
            self.optimizers["decoder"].step()
        # Start states for imagination; with a continuation head, a terminal start gets weight 0.
        cont = None
        if agent.world_model.continue_head is not None and "is_terminal" in batch:
            cont = 1.0 - batch["is_terminal"].to(h.device).float().flatten(0, 1)
        start = (h.detach().flatten(0, 1), z.detach().flatten(0, 1), cont)
        return start, metrics

    def train_behavior(self, start) -> dict[str, torch.Tensor]:
        """start = (h (N, deter), z (N, stoch), continuation (N,) or None), detached."""
        agent, bh = self.agent, self.agent.config.behavior
        for name in ("actor", "critic"):
            self.optimizers[name].zero_grad(set_to_none=True)
        with agent.autocast():
            actor_loss, critic_loss, metrics = agent.behavior.loss(agent.world_model, *start)
        # Only the actor's and critic's parameters receive gradients: the world model is frozen
        # here, and autograd skips its weight gradients entirely.
        (actor_loss + critic_loss).backward(inputs=self.actor_params + self.critic_params)
        self._sync(self.actor_params + self.critic_params)
        metrics["actor_grad_norm"] = torch.nn.utils.clip_grad_norm_(self.actor_params, bh.grad_clip)
        metrics["critic_grad_norm"] = torch.nn.utils.clip_grad_norm_(self.critic_params, bh.grad_clip)
        self.optimizers["actor"].step()
        self.optimizers["critic"].step()
        agent.behavior.update_target()
        return metrics

    def update(self, batch: dict) -> dict[str, float]:
        self.agent.train()
        start, metrics = self.train_world_model(batch)
        metrics.update(self.train_behavior(start))
        return metric_values(metrics)

    def train_encoder(self, batch: dict) -> dict[str, float]:
        """One update of the encoder warm start (train.encoder_warmup): the embeddings' InfoNCE moves only
        the encoder and the NCE's embedding projection (the other parameters get no gradient, so Adam
        leaves them); the RSSM, the heads and the actor-critic wait for the full updates."""
        self.agent.train()
        opt = self.optimizers["model"]
        opt.zero_grad(set_to_none=True)
        with self.agent.autocast():
            loss, metrics = self.agent.world_model.encoder_warmup_loss(batch)
        loss.backward()
        self._sync(self.model_params)
        metrics["model_grad_norm"] = torch.nn.utils.clip_grad_norm_(
            self.model_params, self.agent.config.world_model.grad_clip
        )
        opt.step()
        self.agent.world_model.update_target_encoder()
        return metric_values(metrics)

    def state_dict(self) -> dict:
        return {
            "agent": self.agent.state_dict(),
            "optimizers": {k: opt.state_dict() for k, opt in self.optimizers.items()},
        }

    def load_state_dict(self, state: dict) -> None:
        self.agent.load_state_dict(state["agent"])
        for k, opt in self.optimizers.items():
            opt.load_state_dict(state["optimizers"][k])


def metric_values(metrics: dict[str, torch.Tensor]) -> dict[str, float]:
    """0-d metric tensors -> floats, with one host sync."""
    names = list(metrics)
    return dict(zip(names, torch.stack([metrics[k].detach().float().reshape(()) for k in names]).tolist()))


def _adam(params, lr: float, eps: float, weight_decay: float) -> torch.optim.Optimizer:
    """Adam with DreamerV2's weight decay: every step multiplies each weight by (1 - weight_decay).
    AdamW multiplies by (1 - lr * its decay), so its decay is weight_decay / lr. The fused kernel
    (CPU and CUDA) is one pass."""
    decay = weight_decay / lr
    try:
        return torch.optim.AdamW(params, lr=lr, eps=eps, weight_decay=decay, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.AdamW(params, lr=lr, eps=eps, weight_decay=decay, foreach=True)
