"""Held-out world-model metrics and the paper's Fig. 8 picture.

`held_out_metrics`: the world-model loss terms on held-out episodes (no update), the reward
prediction error, and cross-view retrieval accuracy: filter each sequence with one camera only, then
find the same time step among the other camera's candidates in the batch (chance = 1 / (B*T)).
For contrastive methods the candidates are the other view's image embeddings, scored with the NCE
projections; for reconstruction methods the states filtered from the other view (cosine).

`reconstruction_figure`: rows of frames; per frame the cameras side by side, then the
reconstruction of every view from the fused latent (the detached decoder for decoder-free methods),
then open-loop imagined frames after a few context steps.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch


@torch.no_grad()
def _filter(agent, images, action, is_first, view_mask):
    """Posterior states (B, T, F) of sequences filtered with the given cameras present."""
    wm = agent.world_model
    b, t = images.shape[:2]
    with agent.autocast():
        x = wm.encoder_input(images, view_mask)
        embed = wm.encoder(x).reshape(b, t, wm.experts, -1)
        h, z, _, _ = wm.rssm.observe(embed, action, is_first, wm.expert_mask(view_mask))
        return wm.feat(h, z).float(), embed.float()


@torch.no_grad()
def posterior_image_share(agent, batch: dict) -> float:
    """How much the posterior reads the image rather than h_t: the spread over the batch's steps of the
    posterior's image term W_e e_t against that of its h term W_h h_t (each the mean over units of the
    standard deviation). Near 0 the anchor of the NCE carries almost nothing of x_t, and neither
    objective nor probe can learn the state from the image. On reacher frames, freshly built at
    learn_small: 0.045 with PyTorch's default init, 0.20 with Glorot, 2.7 with a normalised embedding."""
    wm = agent.world_model
    images = batch["images"].to(agent.device)
    b, t = images.shape[:2]
    with agent.autocast():
        x = wm.encoder_input(images, None)
        embed = wm.encoder(x).reshape(b, t, wm.experts, -1)
        h, _, _, _ = wm.rssm.observe(
            embed, batch["action"].to(agent.device).float(), batch["is_first"].to(agent.device).bool()
        )
        h_term = wm.rssm.post_h(h).float().flatten(0, 1)
        image_term = wm.rssm.post_e(embed).float().flatten(0, 2)
    return float(image_term.std(0).mean() / h_term.std(0).mean().clamp(min=1e-12))


@torch.no_grad()
def cross_view_retrieval(agent, batch: dict, source: int = 0, target: int = 1) -> float:
    wm = agent.world_model
    device = agent.device
    images = batch["images"].to(device)
    b, t, v = images.shape[:3]
    if v < 2:
        return float("nan")
    action = batch["action"].to(device).float()
    is_first = batch["is_first"].to(device).bool()
    only = torch.zeros(b, t, v, dtype=torch.bool, device=device)
    src_mask, dst_mask = only.clone(), only.clone()
    src_mask[..., source] = True
    dst_mask[..., target] = True
    feat_src, _ = _filter(agent, images, action, is_first, src_mask)
    if wm.contrastive_head is not None and not wm.stacked:
        with agent.autocast():
            x = wm.encoder_input(images[:, :, target : target + 1], None)
            cand = wm.contrastive_head.embed_proj(wm.encoder(x)).float().reshape(b * t, -1)
            query = wm.contrastive_head.state_proj(feat_src).float().reshape(b * t, -1)
            if wm.contrastive_head.temperature > 0:  # scored as training scores them: by cosine
                cand = torch.nn.functional.normalize(cand, dim=-1)
    else:
        feat_dst, _ = _filter(agent, images, action, is_first, dst_mask)
        query = torch.nn.functional.normalize(feat_src.reshape(b * t, -1), dim=-1)
        cand = torch.nn.functional.normalize(feat_dst.reshape(b * t, -1), dim=-1)
    best = (query @ cand.T).argmax(-1)
    return float((best == torch.arange(b * t, device=device)).float().mean())


@torch.no_grad()
def held_out_metrics(agent, batch: dict) -> dict[str, float]:
    agent.eval()
    with agent.autocast():
        _, metrics, h, z = agent.world_model.loss(batch)
        predicted = agent.world_model.reward(agent.world_model.feat(h, z))
    reward = batch["reward"].to(agent.device).float()
    out = {k: float(v) for k, v in metrics.items()}
    out["reward_mse"] = float((predicted - reward).square().mean())
    out["reward_mae"] = float((predicted - reward).abs().mean())
    out["posterior_image_share"] = posterior_image_share(agent, batch)
    if batch["images"].shape[2] >= 2:
        out["cross_view_retrieval"] = cross_view_retrieval(agent, batch)
        out["retrieval_chance"] = 1.0 / (batch["images"].shape[0] * batch["images"].shape[1])
    agent.train()
    return out


def _to_uint8(images: torch.Tensor) -> np.ndarray:
    """(..., 3, H, W) float [0, 1] -> (..., H, W, 3) uint8."""
    return (images.clamp(0, 1) * 255).round().to(torch.uint8).movedim(-3, -1).cpu().numpy()


def _label(tile: np.ndarray, text: str) -> np.ndarray:
    import cv2  # lazy: ~0.1-0.2 s beyond torch (measured); only the Fig. 8 picture draws with it

    bar = np.full((12, tile.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, text, (2, 9), cv2.FONT_HERSHEY_PLAIN, 0.7, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, tile], 0)


@torch.no_grad()
def reconstruction_figure(
    agent, batch: dict, path: Path, views: list[str], frames: int = 6, context: int = 5, sequence: int = 0
) -> Path:
    """Write the Fig. 8-style PNG for one sequence of `batch`; returns its path."""
    import cv2  # lazy: as _label's

    agent.eval()
    images = batch["images"][sequence : sequence + 1]
    one = {k: v[sequence : sequence + 1] for k, v in batch.items() if torch.is_tensor(v)}
    t = images.shape[1]
    context = min(context, t - 1)
    feat, _ = _filter(
        agent,
        images.to(agent.device),
        one["action"].to(agent.device).float(),
        one["is_first"].to(agent.device).bool(),
        None,
    )
    recon = agent.world_model.decode(feat)[0]  # (T, V, 3, H, W)
    model = agent.open_loop_prediction(one, context=context)["model"][0]
    truth = _to_uint8(images[0].float() / 255.0)  # (T, V, H, W, 3)
    recon, model = _to_uint8(recon), _to_uint8(model)
    posterior_steps = np.linspace(0, context - 1, min(frames // 2, context)).round().astype(int)
    open_loop_steps = np.linspace(context, t - 1, max(1, frames - len(posterior_steps))).round().astype(int)
    rows = []
    for step in list(posterior_steps) + list(open_loop_steps):
        kind = "rec" if step < context else "pred"
        source = recon if step < context else model
        tiles = [_label(truth[step, i], f"{name} t={step}") for i, name in enumerate(views)]
        tiles += [_label(source[step, i], f"{kind} {name}") for i, name in enumerate(views)]
        rows.append(np.concatenate(tiles, 1))
    grid = np.concatenate(rows, 0)
    grid = cv2.resize(grid, (grid.shape[1] * 2, grid.shape[0] * 2), interpolation=cv2.INTER_NEAREST)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    cv2.imwrite(str(tmp), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
    tmp.replace(path)
    agent.train()
    return path
