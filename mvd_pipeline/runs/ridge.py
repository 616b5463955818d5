"""Ridge regression from features to targets, and R^2 per group of target columns: pure numpy, no
model and no dataset (the probe of `runs/probe.py` is built on it).

Features and targets are standardised on the fit steps (scales floored at 1% of the typical one;
features constant on the fit steps get no weight); the strength is alpha = c * n_fit with c picked per
target group from `RIDGE_C` by a held-out-within-fit search (4-fold over the fit episodes; the last
quarter of the steps when there is one fit episode; the largest c when no c beats the mean there),
then refit on all of them. Closed form in float64 (primal or dual, whichever matrix is smaller).

    R^2 of a group = 1 - SSE / SST,  summed over the group's dimensions and the scored steps,
    SST around the scored steps' own mean.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mvd_pipeline.errors import UserError

RIDGE_C = tuple(10.0**k for k in range(-5, 4))  # alpha = c * (fit steps), searched
INNER_FOLDS = 4  # the strength is picked by k-fold over the fit episodes
MIN_EPISODES = 2
# k of the cross-validations over episodes (`mvd eval`; `mvd probe` on episodes that are not the
# run's own split). 40 reacher episodes show 40 targets, a tenth held out only 4: on one model
# blind_left's to_target R^2 read 0.46 on 4 held-out episodes and 0.05 with all 40 scored.
CV_FOLDS = 5
Groups = list[tuple[str, int]]


def cv_folds(episodes: int, folds: int = CV_FOLDS) -> int:
    """The k of a k-fold cross-validation over `episodes` episodes: never more folds than episodes."""
    return min(episodes, folds)


@dataclass
class Ridge:
    x_mean: np.ndarray
    x_scale: np.ndarray
    y_mean: np.ndarray
    y_scale: np.ndarray
    weight: np.ndarray  # (F', S) on the kept standardised features and standardised targets
    c: dict[str, float]  # per target group: alpha / n_fit
    search: dict = field(default_factory=dict)  # group -> {c: held-out-within-fit R^2 (standardised)}
    keep: np.ndarray | None = None  # (F,) bool: the features that vary on the fit steps (None: all)

    def predict(self, x: np.ndarray) -> np.ndarray:
        xs = (np.asarray(x, np.float64) - self.x_mean) / self.x_scale
        if self.keep is not None:
            xs = xs[:, self.keep]
        return xs @ self.weight * self.y_scale + self.y_mean


def _standardise(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and scale per column. The scale is floored at 1% of the columns' RMS spread: a column that
    (almost) never moves on the fit steps (a saturated unit, an unused class) is not blown up into a
    huge input that another episode's small change turns into a wild prediction."""
    mean = a.mean(0)
    std = a.std(0)
    typical = float(np.sqrt(np.mean(std**2))) if std.size else 0.0
    scale = np.maximum(std, 1e-2 * typical) if typical > 0 else np.ones_like(std)
    scale[scale <= 0] = 1.0
    return mean, scale


def _solver(x: np.ndarray, y: np.ndarray):
    """alpha -> weights (F, S) of ridge on (x, y), one eigendecomposition for all alphas."""
    n, d = x.shape
    if n >= d:
        evals, vecs = np.linalg.eigh(x.T @ x)
        proj = vecs.T @ (x.T @ y)
        return lambda alpha: vecs @ (proj / (np.maximum(evals, 0.0) + alpha)[:, None])
    evals, vecs = np.linalg.eigh(x @ x.T)  # dual: w = x^T (x x^T + alpha)^-1 y
    proj = vecs.T @ y
    return lambda alpha: x.T @ (vecs @ (proj / (np.maximum(evals, 0.0) + alpha)[:, None]))


def fit_ridge(
    x: np.ndarray,
    y: np.ndarray,
    episode: np.ndarray | None = None,
    groups: Groups | None = None,
    cs: Sequence[float] = RIDGE_C,
) -> Ridge:
    """Ridge from features x (N, F) to targets y (N, S); the strength picked per target group on
    held-out fit episodes.

    episode (N,): the episode of each row, for the inner search: k-fold over the fit episodes
    (k = min(INNER_FOLDS, episodes); episode j in fold j mod k); with one episode, its last quarter of
    steps is the validation part.
    groups: (name, size) of the target columns (default: one group per column). Each group gets the c
    with the best validation R^2 over its columns (ridge solves every column independently, so one
    group's choice does not affect another's weights); the largest c when none scores above 0.
    """
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64).reshape(len(x), -1)
    if len(x) < 2:
        raise UserError(f"the probe needs at least 2 steps to fit on, not {len(x)}")
    groups = [(str(i), 1) for i in range(y.shape[1])] if groups is None else list(groups)
    if sum(size for _, size in groups) != y.shape[1]:
        raise ValueError(f"groups {groups} do not cover the {y.shape[1]} target columns")
    # A feature constant on the fit steps (an unused class, a dead unit) gets no weight at all: it has
    # nothing to fit with, and another episode where it moves must not move the prediction.
    std = x.std(0)
    keep = std > 1e-6 * max(float(np.sqrt(np.mean(std**2))), 1e-12)
    x_mean, x_scale = _standardise(x)
    y_mean, y_scale = _standardise(y)
    xs, ys = ((x - x_mean) / x_scale)[:, keep], (y - y_mean) / y_scale
    if xs.shape[1] == 0:  # nothing varies: the prediction is the fit mean
        xs = np.zeros((len(x), 1))
        keep = np.zeros(x.shape[1], bool)
        keep_any = False
    else:
        keep_any = True
    ids = np.zeros(len(x), np.int64) if episode is None else np.asarray(episode)
    distinct = list(dict.fromkeys(ids.tolist()))
    if len(distinct) >= 2:  # k-fold over the fit episodes
        k = min(INNER_FOLDS, len(distinct))
        folds = [np.isin(ids, distinct[j::k]) for j in range(k)]
    else:  # one episode: its last quarter of steps
        val = np.zeros(len(x), bool)
        val[len(x) - max(1, len(x) // 4) :] = True
        folds = [val]
    bounds = np.cumsum([0] + [size for _, size in groups])
    chosen = {name: 1e-2 for name, _ in groups}  # when there is too little to search on
    search: dict[str, dict[float, float]] = {name: {} for name, _ in groups}
    folds = [val for val in folds if val.any() and (~val).sum() >= 2]
    if folds:
        sse = np.zeros((len(cs), y.shape[1]))
        sst = np.zeros(y.shape[1])
        for val in folds:
            solve = _solver(xs[~val], ys[~val])
            n_tr = int((~val).sum())
            yv = ys[val]
            sst += ((yv - yv.mean(0)) ** 2).sum(0)
            for i, c in enumerate(cs):
                sse[i] += ((yv - xs[val] @ solve(c * n_tr)) ** 2).sum(0)
        for (name, _), lo, hi in zip(groups, bounds[:-1], bounds[1:]):
            total = float(sst[lo:hi].sum())
            for i, c in enumerate(cs):
                score = 1.0 - float(sse[i, lo:hi].sum()) / total if total > 0 else -math.inf
                search[name][float(c)] = score if math.isfinite(score) else -math.inf
            best = max(search[name], key=lambda c: search[name][c])
            # No strength beats answering the mean on the inner folds: the probe found nothing, so it
            # shrinks all the way (about the fit mean) rather than trusting the least bad overfit.
            chosen[name] = best if search[name][best] > 0 else float(max(cs))
    solve = _solver(xs, ys)
    weight = np.zeros((xs.shape[1], y.shape[1]))
    for c in set(chosen.values()):
        full = solve(c * len(x))
        for (name, _), lo, hi in zip(groups, bounds[:-1], bounds[1:]):
            if chosen[name] == c:
                weight[:, lo:hi] = full[:, lo:hi]
    if not keep_any:
        return Ridge(x_mean, x_scale, y_mean, y_scale, np.zeros((0, y.shape[1])), chosen, search, keep)
    return Ridge(x_mean, x_scale, y_mean, y_scale, weight, chosen, search, keep)


def r2_by_group(y: np.ndarray, pred: np.ndarray, groups: Groups) -> dict[str, float]:
    """1 - SSE/SST per group, summed over its dimensions and steps (SST around y's own mean);
    NaN where the group does not vary over these steps."""
    y = np.asarray(y, np.float64).reshape(len(y), -1)
    pred = np.asarray(pred, np.float64).reshape(y.shape)
    sse = ((y - pred) ** 2).sum(0)
    sst = ((y - y.mean(0)) ** 2).sum(0)
    out, start = {}, 0
    for name, size in groups:
        e, s = float(sse[start : start + size].sum()), float(sst[start : start + size].sum())
        out[name] = 1.0 - e / s if s > 1e-12 * max(1, len(y)) else float("nan")
        start += size
    return out


def mean_r2(r2: dict[str, float]) -> float:
    values = [v for v in r2.values() if math.isfinite(v)]
    return float(np.mean(values)) if values else float("nan")


def kfold_r2(
    xs: Sequence[np.ndarray], ys: Sequence[np.ndarray], groups: Groups, folds: int = CV_FOLDS
) -> dict[str, float]:
    """k-fold over episodes (k = cv_folds(episodes, folds); episode i in fold i mod k): every episode is
    predicted by a probe fit on the others; R^2 over all the pooled predictions. Needs 2+ episodes."""
    if len(xs) < MIN_EPISODES:
        raise UserError(f"the probe needs at least {MIN_EPISODES} episodes, not {len(xs)}")
    k = cv_folds(len(xs), folds)
    preds = [None] * len(xs)
    for fold in range(k):
        fit = [i for i in range(len(xs)) if i % k != fold]
        ridge = fit_ridge(
            np.concatenate([xs[i] for i in fit]),
            np.concatenate([ys[i] for i in fit]),
            np.concatenate([np.full(len(xs[i]), i) for i in fit]),
            groups,
        )
        for i in range(len(xs)):
            if i % k == fold:
                preds[i] = ridge.predict(xs[i])
    return r2_by_group(np.concatenate(ys), np.concatenate(preds), groups)
