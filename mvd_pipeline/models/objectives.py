"""Representation objectives: reconstruction, (multi-view) InfoNCE with overshooting.

InfoNCE (Dreaming, Okada & Taniguchi 2021; paper eq. 6): the score of a model state s and an image
embedding e is <P_s(s), P_e(e)> / sqrt(dim), two learned linear projections. The image side is the
embedding of an independently random-shifted crop.

Multi-view positive set (the paper's Fig. 2): for the state at (b, t) the positives are the crop
embeddings of *every* view at (b, t); the negatives are the embeddings of all other (b', t') from the
same and the other views. The paper does not say how several positives enter the loss; we score each
positive against the shared set of negatives (other same-time views are neither positive nor
negative for it) and average over the positives:

    l(b,t) = mean_v [ -s_v + log(exp(s_v) + sum_{(b',t') != (b,t), v'} exp(s_{b't'v'})) ].

With one view (or channel-stacked views, one embedding per step) this is exactly Dreaming's InfoNCE.

Overshooting (eq. 5): for k >= 1 the state at t is predicted from the posterior state at t-k by an
auxiliary *linear* dynamics model in the projected score space, s_t = A s_{t-1} + B a_{t-1}, which is
independent of the RSSM (Dreaming's "independent linear dynamics"); A starts at identity. Only the NCE
term is overshot: the KL stays the RSSM's one-step KL (our choice; the paper writes KL inside the sum,
but a k-step KL would be PlaNet's latent overshooting, which DreamerV2 dropped). Predictions whose
window crosses an episode start are left out.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def multiview_info_nce(
    anchors: torch.Tensor,
    targets: torch.Tensor,
    target_mask: torch.Tensor | None = None,
    anchor_valid: torch.Tensor | None = None,
    positive_mask: torch.Tensor | None = None,
    standardize: bool = False,
    excluded: torch.Tensor | None = None,
    temperature: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Multi-positive InfoNCE over projected scores.

    anchors (K, N, P): K predictions (overshooting distances, or views) of the state of each of N = B*T
    steps; targets (N, V, P): embeddings of every view at each step; target_mask (N, V) drops missing
    views; anchor_valid (K, N) drops anchors. Positives of anchor (k, i) are targets[i, :], or only the
    views that positive_mask (K, 1 or N, V) allows (the others at step i are neither positive nor
    negative).
    standardize: each projected feature is scaled to zero mean and unit variance over the batch
    (anchors per k over the valid ones, targets over the present ones), as batch norm does.
    excluded (N, N) bool: step j is no negative of step i where True (see `neighbours`).
    temperature > 0: score by cosine similarity / temperature (SimCLR, MoCo) instead of <a, e> / sqrt(P).
    Returns (loss per k (K,), top-1 accuracy per k (K,)): accuracy counts an anchor correct when the
    best-scoring candidate among all N*V is one of its positives.
    """
    k, n, p = anchors.shape
    v = targets.shape[1]
    if standardize:
        anchors = standardize_features(anchors, None if anchor_valid is None else anchor_valid[..., None], dim=1)
        targets = standardize_features(
            targets.reshape(1, n * v, p), None if target_mask is None else target_mask.reshape(1, n * v, 1), dim=1
        ).reshape(n, v, p)
    if temperature > 0:
        anchors, targets = F.normalize(anchors.float(), dim=-1), F.normalize(targets.float(), dim=-1)
    scale = 1.0 / temperature if temperature > 0 else 1.0 / math.sqrt(p)
    scores = (anchors.reshape(k * n, p) @ targets.reshape(n * v, p).T).float() * scale
    scores = scores.reshape(k, n, n, v)
    eye = torch.eye(n, dtype=torch.bool, device=scores.device)
    if excluded is not None:
        eye = eye | excluded
    negatives = scores.masked_fill(eye[None, :, :, None], float("-inf"))
    if target_mask is not None:
        negatives = negatives.masked_fill(~target_mask[None, None], float("-inf"))
    negative_lse = torch.logsumexp(negatives.flatten(2), dim=-1)  # (K, N)
    positive = scores.diagonal(dim1=1, dim2=2).transpose(1, 2)  # (K, N, V)
    per_positive = torch.logaddexp(positive, negative_lse[..., None]) - positive
    allowed = None if target_mask is None else target_mask[None]
    if positive_mask is not None:
        allowed = positive_mask if allowed is None else allowed & positive_mask
    if allowed is None:
        per_anchor = per_positive.mean(-1)
        best_positive = positive.max(-1).values
    else:
        weights = allowed.to(per_positive.dtype).expand_as(per_positive)
        per_anchor = (per_positive * weights).sum(-1) / weights.sum(-1).clamp(min=1.0)
        best_positive = positive.masked_fill(~allowed, float("-inf")).max(-1).values
    best_negative = negatives.flatten(2).max(-1).values
    correct = (best_positive > best_negative).float()
    if anchor_valid is None:
        return per_anchor.mean(-1), correct.mean(-1)
    w = anchor_valid.to(per_anchor.dtype)
    denom = w.sum(-1).clamp(min=1.0)
    return (per_anchor * w).sum(-1) / denom, (correct * w).sum(-1) / denom


def same_episode(is_first: torch.Tensor, k: int) -> torch.Tensor:
    """is_first (B, T) -> (B, T - k) bool: whether step t + k lies in step t's episode (no start in (t, t + k])."""
    firsts = is_first.long().cumsum(1)  # episode starts seen up to and including t
    return firsts[:, k:] == firsts[:, :-k]


def neighbours(b: int, t: int, window: int, device=None) -> torch.Tensor | None:
    """(B*T, B*T) bool: steps of the same sequence at most `window` apart, other than the step itself.
    Adjacent frames of a sequence are near-duplicates (a reacher arm moves a pixel a step), so as
    negatives they push apart states that should be alike. None when window is 0."""
    if window <= 0:
        return None
    step = torch.arange(t, device=device)
    near = (step[:, None] - step[None, :]).abs() <= window
    near.fill_diagonal_(False)
    same = torch.eye(b, dtype=torch.bool, device=device)
    return (same[:, None, :, None] & near[None, :, None, :]).reshape(b * t, b * t)


def other_sequences(b: int, t: int, device=None) -> torch.Tensor:
    """(B*T, B*T) bool: steps of another sequence of the batch. Excluding them leaves as negatives only
    the anchor's own sequence, where what stays constant in an episode (a reacher's target, the
    scene) tells no step from another, so only what moves can."""
    same = torch.eye(b, dtype=torch.bool, device=device)
    return (~same)[:, None, :, None].expand(b, t, b, t).reshape(b * t, b * t)


def standardize_features(x: torch.Tensor, valid: torch.Tensor | None, dim: int, eps: float = 1e-8) -> torch.Tensor:
    """x scaled to zero mean, unit variance along `dim` over the entries that `valid` keeps."""
    x = x.float()
    w = torch.ones_like(x[..., :1]) if valid is None else valid.to(x.dtype)
    count = w.sum(dim, keepdim=True).clamp(min=1.0)
    mean = (x * w).sum(dim, keepdim=True) / count
    var = ((x - mean).square() * w).sum(dim, keepdim=True) / count
    return (x - mean) * torch.rsqrt(var + eps)


class ContrastiveHead(nn.Module):
    """State and embedding projections plus the auxiliary linear dynamics for overshooting."""

    def __init__(
        self,
        feat_dim: int,
        embed_dim: int,
        action_dim: int,
        dim: int,
        overshooting: int,
        standardize: bool = False,
        exclude_window: int = 0,
        temperature: float = 0.0,
    ):
        super().__init__()
        self.standardize, self.exclude_window, self.temperature = standardize, exclude_window, temperature
        self.state_proj = nn.Linear(feat_dim, dim)
        self.embed_proj = nn.Linear(embed_dim, dim)
        self.overshooting = overshooting
        self.dyn_state = nn.Linear(dim, dim, bias=False)
        self.dyn_action = nn.Linear(action_dim, dim)
        self.dyn_state.keep_init = self.dyn_action.keep_init = True  # models/init.py leaves them as set here
        with torch.no_grad():
            self.dyn_state.weight.copy_(torch.eye(dim))
            self.dyn_action.weight.zero_()
            self.dyn_action.bias.zero_()

    def overshoot(self, states: torch.Tensor, action: torch.Tensor, is_first: torch.Tensor):
        """states (B, T, P) projected posterior states; action (B, T, A) = a_{t-1}.
        Returns anchors (K+1, B, T, P) where anchors[k, :, t] predicts step t from step t-k, and
        their validity (K+1, B, T)."""
        anchors, valid = [states], [torch.ones_like(is_first)]
        pred = states
        for k in range(1, self.overshooting + 1):
            shifted = torch.cat([torch.zeros_like(pred[:, :1]), pred[:, :-1]], 1)  # value at t-1
            pred = self.dyn_state(shifted) + self.dyn_action(action)
            anchors.append(pred)
            # valid when t >= k and no episode starts in (t-k, t]
            ok = torch.cat([torch.zeros_like(is_first[:, :k]), same_episode(is_first, k)], 1)
            valid.append(ok)
        return torch.stack(anchors), torch.stack(valid)

    def excluded(self, b: int, t: int, within_sequence: bool, device) -> torch.Tensor | None:
        """(B*T, B*T) bool: the steps that are no negative of a step (its near neighbours, and with
        within_sequence every other sequence's), or None."""
        excluded = neighbours(b, t, self.exclude_window, device)
        if within_sequence:
            others = other_sequences(b, t, device)
            excluded = others if excluded is None else excluded | others
        return excluded

    def per_view_loss(
        self,
        view_feat,
        crop_embed,
        target_mask=None,
        anchor_proj=None,
        own_view=False,
        within_sequence=False,
        standardize=None,
    ):
        """The per-view reading of Fig. 2: each view's own posterior state (B, T, V, F) scored against
        the OTHER views' crops at its step (also its own with own_view); negatives are all other steps
        of every view (within_sequence: of the anchor's own sequence only). anchor_proj projects the
        anchors (default the state projection; the encoder warm start scores embeddings with the
        embedding projection); standardize (None: the head's setting). Returns (loss, accuracy), 0-d."""
        b, t, v = crop_embed.shape[:3]
        project = self.state_proj if anchor_proj is None else anchor_proj
        anchors = project(view_feat).reshape(b * t, v, -1).transpose(0, 1)  # (V, N, P)
        targets = self.embed_proj(crop_embed).reshape(b * t, v, -1)
        eye = torch.eye(v, dtype=torch.bool, device=crop_embed.device)
        positives = (torch.ones_like(eye) if own_view else ~eye)[:, None, :]  # (V, 1, V)
        mask = None if target_mask is None else target_mask.reshape(b * t, v)
        valid = None if mask is None else mask.T  # an absent view has no state of its own
        excluded = self.excluded(b, t, within_sequence, crop_embed.device)
        loss, accuracy = multiview_info_nce(
            anchors,
            targets,
            mask,
            valid,
            positive_mask=positives,
            standardize=self.standardize if standardize is None else standardize,
            excluded=excluded,
            temperature=self.temperature,
        )
        return loss.mean(), accuracy.mean()

    def project(self, feat, crop_embed, action, is_first):
        """feat (B, T, F); crop_embed (B, T, V, E) -> (anchors (K+1, B*T, P), their validity (K+1, B*T),
        targets (B*T, V, P)): what `score` compares, computed once for any number of its terms."""
        b, t, v = crop_embed.shape[:3]
        anchors, valid = self.overshoot(self.state_proj(feat), action, is_first)
        kk = anchors.shape[0]
        return (
            anchors.reshape(kk, b * t, -1),
            valid.reshape(kk, b * t),
            self.embed_proj(crop_embed).reshape(b * t, v, -1),
        )

    def score(self, projected, b, t, target_mask=None, within_sequence=False):
        """InfoNCE per k of `project`'s output for a batch of B sequences of T steps; target_mask (B, T, V).
        within_sequence: the negatives are the other steps of the anchor's own sequence only.
        Returns (loss per k (K+1,), accuracy per k (K+1,))."""
        anchors, valid, targets = projected
        excluded = self.excluded(b, t, within_sequence, targets.device)
        return multiview_info_nce(
            anchors,
            targets,
            None if target_mask is None else target_mask.reshape(b * t, -1),
            None if anchors.shape[0] == 1 else valid,
            standardize=self.standardize,
            excluded=excluded,
            temperature=self.temperature,
        )

    def loss(self, feat, crop_embed, action, is_first, target_mask=None, within_sequence=False):
        """feat (B, T, F); crop_embed (B, T, V, E); target_mask (B, T, V) or None: `score` of `project`."""
        b, t = crop_embed.shape[:2]
        return self.score(self.project(feat, crop_embed, action, is_first), b, t, target_mask, within_sequence)


def image_log_loss(pred: torch.Tensor, target: torch.Tensor, views: int, mask: torch.Tensor | None = None):
    """Negative log-likelihood of a unit-variance Gaussian over pixels (constant dropped):
    0.5 * squared error summed over each view's pixels, summed over present views, mean over steps.
    pred/target (N, 3V, H, W); mask (N, V) drops missing cameras (there is nothing to reconstruct)."""
    err = 0.5 * (pred.float() - target).square().reshape(pred.shape[0], views, -1).sum(-1)
    if mask is not None:
        err = err * mask.to(err.dtype)
    return err.sum(-1).mean()
