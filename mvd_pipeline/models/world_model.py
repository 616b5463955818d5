"""The world model: shared encoder -> per-view posteriors -> fusion -> RSSM -> objectives.

One class serves all six methods; the method's row (config.latent / objective / view_fusion) picks
the latent kind, the representation loss and how views enter:
  * "stack": views are concatenated on the colour channels (3V input channels, one posterior);
    a missing camera is a black image.
  * "poe": every view goes through the same encoder (views folded into the batch dimension), gives
    its own posterior expert, and the experts are fused; a missing camera is masked out of the fusion.
The decoder always outputs 3V channels from the (fused) latent (one image per view). For PoE methods
this is the cheapest way to draw every view from the global state (one decoder pass, no view
embedding); it is what Fig. 8 of the paper shows. Decoder-free methods train it on detached latents.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from mvd_pipeline.errors import UserError
from mvd_pipeline.image_size import IMAGE_SIZE
from mvd_pipeline.models.config import WorldModelConfig, resolved_free_nats
from mvd_pipeline.models.encoder import MLP, ConvDecoder, ConvEncoder, images_to_float, random_shift, sequence_shift
from mvd_pipeline.models.fusion import CATEGORICAL_RULES, check_view_mask
from mvd_pipeline.models.objectives import ContrastiveHead, image_log_loss, same_episode
from mvd_pipeline.models.rssm import RSSM

OBJECTIVES = ("reconstruction", "contrastive", "multiview_contrastive")
FUSIONS = ("stack", "poe")
NCE_ANCHORS = ("fused", "per_view", "both")
CROP_SHIFTS = ("image", "sequence")
NCE_TARGETS = ("online", "ema")


class WorldModel(nn.Module):
    def __init__(self, config: WorldModelConfig, num_views: int, action_dim: int, image_size: int = IMAGE_SIZE):
        super().__init__()
        c = self.config = config
        # Recipe values (--set reaches them): a UserError names the known ones.
        for key, value, known in (
            ("objective", c.objective, OBJECTIVES),
            ("view_fusion", c.view_fusion, FUSIONS),
            ("nce_anchor", c.nce_anchor, NCE_ANCHORS),
            ("crop_shift", c.crop_shift, CROP_SHIFTS),
            ("categorical_fusion", c.categorical_fusion, CATEGORICAL_RULES),
            ("nce_target", c.nce_target, NCE_TARGETS),
        ):
            if value not in known:
                raise UserError(f"unknown world_model.{key} {value!r}; known: {', '.join(known)}")
        self.num_views, self.action_dim, self.image_size = num_views, action_dim, image_size
        self.stacked = c.view_fusion == "stack"
        self.experts = 1 if self.stacked else num_views
        self.contrastive = c.objective != "reconstruction"
        in_ch = 3 * num_views if self.stacked else 3
        self.encoder = ConvEncoder(in_ch, c.cnn_depth, image_size, c.act, c.cnn_norm, c.embed_norm)
        self.rssm = RSSM(c, self.encoder.out_dim, action_dim)
        feat = self.rssm.feat_dim
        self.feat_dim = feat
        self.decoder = ConvDecoder(feat, 3 * num_views, c.cnn_depth, image_size, c.act, c.cnn_norm)
        if c.reward_heads < 1:
            raise UserError(f"world_model.reward_heads is {c.reward_heads}; it needs at least 1")
        if c.nce_sequence_scale < 0:
            raise UserError(f"world_model.nce_sequence_scale is {c.nce_sequence_scale}; use 0 (off) or a weight > 0")
        if c.reward_overshooting < 0:
            raise UserError(f"world_model.reward_overshooting is {c.reward_overshooting}; use 0 (off) or K >= 1 steps")
        self.reward_head = MLP(feat, c.mlp_units, c.mlp_layers, 1, c.act, c.norm)
        # The other members of the reward ensemble; the first keeps its name, so one-head checkpoints load.
        self.extra_reward_heads = nn.ModuleList(
            MLP(feat, c.mlp_units, c.mlp_layers, 1, c.act, c.norm) for _ in range(c.reward_heads - 1)
        )
        self.continue_head = MLP(feat, c.mlp_units, c.mlp_layers, 1, c.act, c.norm) if c.continue_head else None
        self.contrastive_head = (
            ContrastiveHead(
                feat,
                self.encoder.out_dim,
                action_dim,
                c.contrastive_dim,
                c.overshooting,
                c.nce_standardize,
                c.nce_exclude_window,
                c.nce_temperature,
            )
            if self.contrastive
            else None
        )
        if not 0.0 <= c.nce_target_momentum < 1.0:
            raise UserError(
                f"world_model.nce_target_momentum is {c.nce_target_momentum}; use a value in [0, 1) (0.95: CURL's)"
            )
        # The crops' encoder when nce_target = "ema": no gradient, moved by `update_target_encoder`.
        self.target_encoder = (
            copy.deepcopy(self.encoder).requires_grad_(False) if self.contrastive and c.nce_target == "ema" else None
        )
        self.free_nats = resolved_free_nats(c)

    def reset_target_encoder(self) -> None:
        """The target encoder becomes the encoder (at construction, after the initialisation)."""
        if self.target_encoder is not None:
            self.target_encoder.load_state_dict(self.encoder.state_dict())

    @torch.no_grad()
    def update_target_encoder(self) -> None:
        """One moving-average step toward the encoder, after each optimiser step."""
        if self.target_encoder is None:
            return
        keep = self.config.nce_target_momentum
        for target, source in zip(self.target_encoder.parameters(), self.encoder.parameters()):
            target.lerp_(source.detach(), 1.0 - keep)

    def enable_compile(self) -> None:
        self.encoder.compile(dynamic=False)
        self.decoder.compile(dynamic=False)
        self.rssm.enable_compile()

    # ----- pieces used by training and by the acting API -----

    def encoder_input(self, images: torch.Tensor, view_mask: torch.Tensor | None) -> torch.Tensor:
        """uint8 (..., V, 3, H, W) -> float encoder input: (N, 3V, H, W) stacked or (N*V, 3, H, W)."""
        x = images_to_float(images)
        h, w = x.shape[-2:]
        if self.stacked:
            if view_mask is not None:  # a missing camera is a black image for the stacked baselines
                x = torch.where(view_mask[..., None, None, None], x, torch.full_like(x, -0.5))
            return x.reshape(-1, 3 * self.num_views, h, w)
        return x.reshape(-1, 3, h, w)

    def expert_mask(self, view_mask: torch.Tensor | None) -> torch.Tensor | None:
        return None if (self.stacked or view_mask is None) else view_mask

    def dropout_mask(self, mask: torch.Tensor | None, b: int, t: int, device) -> torch.Tensor:
        """Fusion mask with views dropped per sequence (config.view_dropout); never empty."""
        v = self.num_views
        present = torch.ones(b, t, v, dtype=torch.bool, device=device) if mask is None else mask
        keep = torch.rand(b, 1, v, device=device) >= self.config.view_dropout
        fused = present & keep
        return torch.where(fused.any(-1, keepdim=True), fused, present)

    def feat(self, h: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return torch.cat([h, z], -1)

    def decode(self, feat: torch.Tensor) -> torch.Tensor:
        """feat (..., F) -> images (..., V, 3, H, W) float in [0, 1]."""
        lead = feat.shape[:-1]
        out = self.decoder(feat.reshape(-1, feat.shape[-1])).float()
        out = out.reshape(*lead, self.num_views, 3, self.image_size, self.image_size)
        return (out + 0.5).clamp(0.0, 1.0)

    def reward_ensemble(self, feat: torch.Tensor) -> torch.Tensor:
        """feat (..., F) -> every reward head's prediction (E, ...)."""
        heads = (self.reward_head, *self.extra_reward_heads)
        return torch.stack([head(feat).squeeze(-1).float() for head in heads])

    def reward(self, feat: torch.Tensor) -> torch.Tensor:
        """The predicted reward: the mean of the reward heads."""
        return self.reward_ensemble(feat).mean(0)

    def overshot_reward_loss(self, h, z, action, reward, is_first) -> torch.Tensor:
        """Sum over k = 1..K of the reward loss at t + k, predicted from the prior rolled open loop from
        the posterior at t with the executed actions (action[:, t] = a_{t-1}); windows that cross an
        episode start are left out. h, z (B, T, ...) posterior states; the gradient reaches them."""
        t = h.shape[1]
        total = torch.zeros((), device=h.device)
        h, z = h[:, :-1], z[:, :-1]
        for k in range(1, min(self.config.reward_overshooting, t - 1) + 1):
            b, n = h.shape[:2]
            h, z = self.rssm.img_step(h.reshape(b * n, -1), z.reshape(b * n, -1), action[:, k:].reshape(b * n, -1))
            h, z = h.reshape(b, n, -1), z.reshape(b, n, -1)
            valid = same_episode(is_first, k).float()
            err = 0.5 * (self.reward_ensemble(self.feat(h, z)) - reward[:, k:]).square()  # (E, B, T - k)
            total = total + (err * valid).sum() / (err.shape[0] * valid.sum()).clamp(min=1.0)
            h, z = h[:, :-1], z[:, :-1]
        return total

    def crops(self, x: torch.Tensor, b: int, t: int) -> torch.Tensor:
        """The NCE's image side: random-shift crops of the encoder input x (B*T*experts, C, H, W)."""
        c = self.config
        shift = sequence_shift(b, t, self.experts, c.crop_pad, x.device) if c.crop_shift == "sequence" else None
        return random_shift(x, c.crop_pad, shift)

    def encoder_batch(self, batch: dict, device) -> tuple[torch.Tensor, torch.Tensor | None, int, int]:
        """A training batch's images as encoder input, with its checked view mask: (x, view_mask, B, T)."""
        images = batch["images"].to(device, non_blocking=True)
        b, t, v = images.shape[:3]
        if v != self.num_views:
            raise UserError(f"batch has {v} views but the model was built for {self.num_views}")
        view_mask = batch.get("view_mask")
        if view_mask is not None:
            view_mask = view_mask.to(device, non_blocking=True).bool()
            if not self.stacked:  # stacked views take black images for absent cameras
                check_view_mask(view_mask)
        return self.encoder_input(images, view_mask), view_mask, b, t

    def online_embeddings(self, x: torch.Tensor, b: int, t: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(embedding of x, embedding of the NCE's image side) from the encoder being trained: with crops
        one batched pass for both; without, the positive is the image the posterior saw, encoded once."""
        if self.contrastive and self.config.crop_pad > 0:
            n = x.shape[0]  # b * t (stacked) or b * t * v (PoE)
            embed_all = self.encoder(torch.cat([x, self.crops(x, b, t)]))
            return embed_all[:n], embed_all[n:]
        embed = self.encoder(x)
        return embed, embed

    # ----- encoder warm start (train.encoder_warmup) -----

    def check_encoder_warmup(self) -> None:
        """One line before any work: the warm start is an InfoNCE, for the contrastive methods."""
        if not self.contrastive:
            raise UserError("train.encoder_warmup is a contrastive warm start; this method reconstructs: set it to 0")

    def encoder_warmup_loss(self, batch: dict):
        """InfoNCE between image embeddings alone, no state: each view's embedding at a step against every
        view's at that step (its own image, or its crop when crop_pad > 0), the other steps as negatives,
        with the within-sequence term at nce_sequence_scale. Trains the encoder and the NCE's embedding
        projection before the RSSM reads them: a fresh state's NCE gradient at the encoder is noise
        (issue 25). The features are always standardised over the batch: reacher frames differ in a few
        pixels: on them this loss sat at chance for 80 updates without it and reached 36% accuracy with it,
        and with only the other views as positives it stayed near chance either way. Returns (loss, metrics)."""
        c = self.config
        x, view_mask, b, t = self.encoder_batch(batch, next(self.parameters()).device)
        embed, crop_embed = (e.reshape(b, t, self.experts, -1) for e in self.online_embeddings(x, b, t))
        head, mask = self.contrastive_head, self.expert_mask(view_mask)

        def nce(within_sequence: bool):
            return head.per_view_loss(
                embed,
                crop_embed,
                mask,
                head.embed_proj,
                own_view=True,
                within_sequence=within_sequence,
                standardize=True,
            )

        loss, accuracy = nce(False)
        metrics = {"warmup_nce": loss, "warmup_nce_accuracy": accuracy}
        if c.nce_sequence_scale > 0:
            within, within_accuracy = nce(True)
            metrics["warmup_nce_within_sequence"] = within
            metrics["warmup_nce_within_sequence_accuracy"] = within_accuracy
            loss = loss + c.nce_sequence_scale * within
        metrics["model_loss"] = loss
        return loss, metrics

    # ----- training loss -----

    def loss(self, batch: dict, probe_decoder: bool | None = None):
        """World-model loss on a batch (layout in models/__init__.py). Returns (loss, metrics, h, z) with
        metrics a dict of 0-d tensors (no host syncs) and h, z the posterior states (B, T, ...)."""
        c = self.config
        device = next(self.parameters()).device
        x, view_mask, b, t = self.encoder_batch(batch, device)
        v = self.num_views
        action = batch["action"].to(device, non_blocking=True).float()
        reward = batch["reward"].to(device, non_blocking=True).float()
        is_first = batch["is_first"].to(device, non_blocking=True).bool()
        if self.target_encoder is not None:
            embed = self.encoder(x)
            with torch.no_grad():
                crop_embed = self.target_encoder(self.crops(x, b, t) if c.crop_pad > 0 else x)
        else:
            embed, crop_embed = self.online_embeddings(x, b, t)
        embed = embed.reshape(b, t, self.experts, -1)
        mask = self.expert_mask(view_mask)
        fusion_mask = (
            self.dropout_mask(mask, b, t, device)
            if (self.training and c.view_dropout > 0 and not self.stacked)
            else mask
        )
        h, z, post, prior = self.rssm.observe(embed, action, is_first, fusion_mask)
        feat = self.feat(h, z)
        latent = self.rssm.latent
        kl_loss, kl = latent.kl_loss(post, prior, self.free_nats, c.kl_balance)
        reward_loss = 0.5 * (self.reward_ensemble(feat) - reward).square().mean()  # every head on its own
        metrics = {
            "kl": kl,
            "kl_loss": kl_loss,
            "reward_loss": reward_loss,
            "post_entropy": latent.entropy(post).mean(),
            "prior_entropy": latent.entropy(prior).mean(),
        }
        if c.reward_overshooting > 0:
            overshot = self.overshot_reward_loss(h, z, action, reward, is_first)
            metrics["reward_loss_overshoot"] = overshot
            reward_loss = reward_loss + overshot
        loss = c.kl_scale * kl_loss + c.reward_loss_scale * reward_loss
        if self.continue_head is not None:
            target = (
                1.0 - batch["is_terminal"].to(device).float() if "is_terminal" in batch else torch.ones_like(reward)
            )
            logits = self.continue_head(feat).squeeze(-1).float()
            cont_loss = nn.functional.binary_cross_entropy_with_logits(logits, target)
            metrics["continue_loss"] = cont_loss
            loss = loss + c.continue_loss_scale * cont_loss
        # Reconstruction: the objective itself, or a probe on detached latents (no gradient to the model).
        # Missing views are left out of the image loss, so their (black) content does not matter.
        steps = b * t
        target = x.reshape(steps, 3 * v, *x.shape[-2:])
        pixel_mask = _flat(view_mask, steps)
        if not self.contrastive:
            image_loss = image_log_loss(self.decoder(feat.reshape(steps, -1)), target, v, pixel_mask)
            metrics["image_loss"] = image_loss
            metrics["decoder_loss"] = image_loss
            loss = loss + c.image_loss_scale * image_loss
        else:
            crop_embed = crop_embed.reshape(b, t, self.experts, -1)
            # The scored state: (h, z sample), or (h, E[z]). At initialisation a sample is mostly sampling
            # noise (near-uniform classes, or std >= min_std), so on frames that differ little (a reacher
            # arm resting on its target) the NCE sits at chance for hundreds of updates; the expectation
            # carries the image signal from the first update.
            nce_feat = feat if c.nce_state == "sample" else self.feat(h, latent.expectation(post))
            head = self.contrastive_head
            projected = head.project(nce_feat, crop_embed, action, is_first)
            nce, accuracy = head.score(projected, b, t, mask)
            metrics["nce"] = nce[0]
            metrics["nce_accuracy"] = accuracy[0]
            nce_loss = nce[0]
            if c.nce_anchor != "fused" and self.experts > 1:
                view_feat = self.feat(
                    h.unsqueeze(2).expand(-1, -1, self.experts, -1),
                    latent.sample(self.rssm.expert_posteriors(h, embed)),
                )
                view_nce, view_accuracy = head.per_view_loss(view_feat, crop_embed, mask)
                metrics["nce_per_view"] = view_nce
                metrics["nce_per_view_accuracy"] = view_accuracy
                nce_loss = view_nce if c.nce_anchor == "per_view" else 0.5 * (nce_loss + view_nce)
            if nce.shape[0] > 1:
                metrics["nce_overshoot"] = nce[1:].sum()
                metrics["nce_accuracy_overshoot"] = accuracy[-1]  # at the farthest distance K
                nce_loss = nce_loss + c.overshooting_scale * nce[1:].sum()
            if c.nce_sequence_scale > 0:
                within, within_accuracy = head.score(projected, b, t, mask, within_sequence=True)
                metrics["nce_within_sequence"] = within[0]
                metrics["nce_within_sequence_accuracy"] = within_accuracy[0]
                nce_loss = nce_loss + c.nce_sequence_scale * (within[0] + c.overshooting_scale * within[1:].sum())
            metrics["nce_loss"] = nce_loss
            loss = loss + c.contrastive_scale * nce_loss
        metrics["model_loss"] = loss  # the representation loss proper (the probe below is apart)
        if self.contrastive and (c.probe_decoder if probe_decoder is None else probe_decoder):
            k = t * (min(b, c.probe_decoder_sequences) if c.probe_decoder_sequences > 0 else b)  # leading steps
            decoder_loss = image_log_loss(
                self.decoder(feat.detach().reshape(steps, -1)[:k]),
                target[:k],
                v,
                None if pixel_mask is None else pixel_mask[:k],
            )
            metrics["decoder_loss"] = decoder_loss
            loss = loss + decoder_loss  # its gradient reaches only the decoder (detached input)
        return loss, metrics, h, z


def _flat(view_mask: torch.Tensor | None, n: int) -> torch.Tensor | None:
    return None if view_mask is None else view_mask.reshape(n, -1)
