"""What the model knows: a linear probe of the true simulator state from the filtered latent.

Datasets and evaluation episodes carry the simulator state (`observation.state`, `StepResult.state`),
which the agent never sees. The probe filters whole episodes with the world model (posterior modes,
`sample=False`; is_first at the episode start, a_{t-1} shifted as the sequence sampler does), takes
the features (h_t, z_t) of every step, and fits a ridge regression from features to each state
dimension on some episodes, then scores it on *other* episodes (or, where no episode is the run's
own training data, by k-fold cross-validation over episodes, so that every episode is scored):

    R^2 of a group = 1 - SSE / SST,  summed over the group's dimensions and the scored steps,
    SST around the scored steps' own mean.

An angle group that wraps (`envs.ANGLE_STATE_GROUPS`: the reacher's joint angles) is scored as the
cos and sin of its angles.

1 means the state is a linear function of the features; 0 is what always answering the scored steps'
mean gets; below 0 is worse than that. A group is a named part of the state (`TaskSpec.state_groups`, stored as the
dataset's `observation.state` names "group.i"); without names the whole state is one group "state".

Ridge: features and targets are standardised on the fit steps (scales floored at 1% of the typical
one; features constant on the fit steps get no weight); the strength is alpha = c * n_fit with c
picked per state group from `RIDGE_C` by a held-out-within-fit search (4-fold over the fit
episodes; the last quarter of the steps when there is one fit episode; the largest c when no c
beats the mean there), then refit on all of them. Closed form in float64 numpy (primal or dual,
whichever matrix is smaller).

View subsets: "all" cameras, then each camera alone ("<view> only"). PoE methods fuse only the
present views (the fusion mask); stacked baselines get black images for the others: the same path as
`mvd eval --views`.

Entry points: `probe_run` (`mvd probe`), `PretrainProbe` (pretrain's held-out metrics),
`cross_validated_r2` (`mvd eval`'s evaluation episodes).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mvd_pipeline.atomic import check_writable, save_figure_atomic
from mvd_pipeline.errors import UserError
from mvd_pipeline.views import check_views

RIDGE_C = tuple(10.0**k for k in range(-5, 4))  # alpha = c * (fit steps), searched
INNER_FOLDS = 4  # the strength is picked by k-fold over the fit episodes
MIN_EPISODES = 2
FEATURES = ("state", "embedding", "pixels")  # what is probed; see episode_features
PIXEL_PROBE_SIZE = 16  # "pixels": frames average-pooled to this size (768 floats a camera)
# k of the cross-validations over episodes (`mvd eval`; `mvd probe` on episodes that are not the
# run's own split). 40 reacher episodes show 40 targets, a tenth held out only 4: on one model
# blind_left's to_target R^2 read 0.46 on 4 held-out episodes and 0.05 with all 40 scored.
CV_FOLDS = 5
Groups = list[tuple[str, int]]


def cv_folds(episodes: int, folds: int = CV_FOLDS) -> int:
    """The k of a k-fold cross-validation over `episodes` episodes: never more folds than episodes."""
    return min(episodes, folds)


# ------------------------------------------------------------------------------------------------
# View subsets and features


def view_subsets(views: Sequence[str], each_view: bool = True) -> list[tuple[str, list[str]]]:
    """[("all", views), ("<view> only", [view]), ...]: the second part only with 2+ views."""
    subsets = [("all", list(views))]
    if each_view and len(views) > 1:
        subsets += [(f"{v} only", [v]) for v in views]
    return subsets


def _batches(episodes: Iterable[dict], max_frames: int):
    """Consecutive episodes of equal length, at most `max_frames` frames per batch."""
    batch: list[dict] = []
    for ep in episodes:
        n = len(ep["action"])
        if batch and (len(batch[0]["action"]) != n or (len(batch) + 1) * n > max_frames):
            yield batch
            batch = []
        batch.append(ep)
    if batch:
        yield batch


def check_features(kind: str, name: str = "probe features") -> None:
    if kind not in FEATURES:
        raise UserError(f"unknown {name} {kind!r}; known: {', '.join(FEATURES)}")


@torch.no_grad()
def episode_features(
    agent,
    episodes: Iterable[dict],
    views: Sequence[str],
    subsets: Sequence[tuple[str, Sequence[str]]],
    max_frames: int = 4096,
    chunk: int = 512,
    kind: str = "state",
) -> dict[str, list[np.ndarray]]:
    """Filtered features (L, F) float32 of whole episodes, for each view subset.

    kind (see FEATURES): "state", the filtered (h, z); "embedding", the present cameras' image
    embeddings, no RSSM (projected into the NCE's score space where the method has one); "pixels", the
    present cameras' frames average-pooled to 16 x 16, no model: what a linear readout of the images gets.

    episodes: dicts with "images" (L, V, 3, H, W) uint8 in `views` order and "action" (L, A) in
    LeRobot's row convention (the action taken at t); the model sees a_{t-1} (0 at the start).
    subsets: (name, present views). Returns {name: [features of each episode, in order]}.
    All subsets go through one RSSM pass, stacked on the batch dimension: PoE rows carry their
    subset's fusion mask (an all-True mask fuses exactly as no mask) over embeddings computed once;
    stacked rows carry their subset's images with the absent cameras black.
    """
    check_features(kind)
    wm = agent.world_model
    device = agent.device
    out: dict[str, list[np.ndarray]] = {name: [] for name, _ in subsets}
    keeps = [torch.tensor([view in present for view in views], dtype=torch.bool) for _, present in subsets]
    if any(not bool(k.any()) for k in keeps):
        raise UserError("a view subset names none of the model's cameras; at least one view is needed")
    was_training = agent.training
    agent.eval()
    try:
        for batch in _batches(episodes, max_frames):
            b, t = len(batch), len(batch[0]["action"])
            images = torch.from_numpy(np.stack([np.asarray(e["images"]) for e in batch]))
            v = images.shape[2]
            if v != len(views) or v != wm.num_views:
                raise UserError(f"episodes have {v} cameras, the model {wm.num_views} ({', '.join(views)})")
            action = torch.from_numpy(np.stack([np.asarray(e["action"], np.float32).reshape(t, -1) for e in batch])).to(
                device
            )
            prev = torch.zeros_like(action)
            prev[:, 1:] = action[:, :-1]
            is_first = torch.zeros(b, t, dtype=torch.bool, device=device)
            is_first[:, 0] = True
            flat = images.reshape(b * t, *images.shape[2:])

            def embed_of(keep: torch.Tensor | None) -> torch.Tensor:
                parts = []
                with agent.autocast():
                    for i in range(0, b * t, chunk):
                        x = flat[i : i + chunk].to(device)
                        m = None if keep is None else keep.to(device).expand(len(x), v)
                        parts.append(wm.encoder(wm.encoder_input(x, m)).float().reshape(len(x), wm.experts, -1))
                return torch.cat(parts).reshape(b, t, wm.experts, -1)

            s = len(subsets)
            if kind == "pixels":
                pooled = F.avg_pool2d(flat.float().flatten(0, 1) / 255.0, flat.shape[-1] // PIXEL_PROBE_SIZE)
                pooled = pooled.reshape(b, t, v, -1)
                for keep, (name, _) in zip(keeps, subsets):
                    out[name].extend(pooled[i][:, keep].reshape(t, -1).numpy() for i in range(b))
                continue
            if wm.stacked:  # the encoder sees the black images: one embedding per subset
                embed = torch.cat([embed_of(None if bool(k.all()) else k) for k in keeps])
                mask = None
            else:  # the embeddings do not depend on the mask
                embed = embed_of(None).repeat(s, 1, 1, 1)
                mask = (
                    None
                    if all(bool(k.all()) for k in keeps)
                    else torch.cat([k.to(device).expand(b, t, v) for k in keeps])
                )
            if kind == "embedding":
                with torch.no_grad(), agent.autocast():
                    head = wm.contrastive_head
                    embed = (
                        (embed if head is None else head.embed_proj(embed))
                        .float()
                        .cpu()
                        .reshape(s, b, t, wm.experts, -1)
                    )
                for j, (keep, (name, _)) in enumerate(zip(keeps, subsets)):
                    e = embed[j] if wm.stacked else embed[j][:, :, keep]
                    out[name].extend(e[i].reshape(t, -1).numpy() for i in range(b))
                continue
            with agent.autocast():
                h, z, _, _ = wm.rssm.observe(
                    embed, prev.repeat(s, 1, 1), is_first.repeat(s, 1), wm.expert_mask(mask), sample=False
                )
                feat = wm.feat(h, z).float().cpu().numpy().reshape(s, b, t, -1)
            for j, (name, _) in enumerate(subsets):
                out[name].extend(feat[j, i] for i in range(b))
    finally:
        agent.train(was_training)
    return out


# ------------------------------------------------------------------------------------------------
# Ridge regression and R^2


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


def probe_targets(ys: Sequence[np.ndarray], groups: Groups) -> tuple[list[np.ndarray], Groups]:
    """The states the probe scores: every angle group (`envs.ANGLE_STATE_GROUPS`) as the cos and the sin
    of each angle, since a raw angle that wraps puts one pose at two far-apart values."""
    from mvd_pipeline.envs import ANGLE_STATE_GROUPS

    if not any(name in ANGLE_STATE_GROUPS for name, _ in groups):
        return list(ys), list(groups)
    bounds = np.cumsum([0] + [size for _, size in groups])
    out = []
    for y in ys:
        y, parts = np.asarray(y, np.float64), []
        for (name, _), lo, hi in zip(groups, bounds[:-1], bounds[1:]):
            part = y[:, lo:hi]
            parts += [np.cos(part), np.sin(part)] if name in ANGLE_STATE_GROUPS else [part]
        out.append(np.concatenate(parts, 1))
    return out, [(name, 2 * size if name in ANGLE_STATE_GROUPS else size) for name, size in groups]


def fit_and_score(
    fit_x: Sequence[np.ndarray],
    fit_y: Sequence[np.ndarray],
    score_x: Sequence[np.ndarray],
    score_y: Sequence[np.ndarray],
    groups: Groups,
) -> tuple[dict[str, float], Ridge]:
    """Fit on the fit episodes (lists of (L, F) / (L, S)), score per group on the score episodes."""
    fit_y, _ = probe_targets(fit_y, groups)
    score_y, groups = probe_targets(score_y, groups)
    episode = np.concatenate([np.full(len(a), i) for i, a in enumerate(fit_x)])
    ridge = fit_ridge(np.concatenate(fit_x), np.concatenate(fit_y), episode, groups)
    y = np.concatenate(score_y)
    return r2_by_group(y, ridge.predict(np.concatenate(score_x)), groups), ridge


def cross_validated_r2(
    xs: Sequence[np.ndarray], ys: Sequence[np.ndarray], groups: Groups, folds: int = CV_FOLDS
) -> dict[str, float]:
    """k-fold over episodes (k = cv_folds(episodes, folds); episode i in fold i mod k): every episode is
    predicted by a probe fit on the others; R^2 over all the pooled predictions. Needs 2+ episodes."""
    if len(xs) < MIN_EPISODES:
        raise UserError(f"the probe needs at least {MIN_EPISODES} episodes, not {len(xs)}")
    ys, groups = probe_targets(ys, groups)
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


# ------------------------------------------------------------------------------------------------
# States from a dataset


def dataset_state_groups(info: dict) -> Groups:
    from mvd_pipeline.data.features import STATE, state_groups_of

    return state_groups_of(info["features"].get(STATE))


def task_state_groups(task: str, state_dim: int) -> Groups:
    """The task's groups when they describe a `state_dim`-float state, else one group "state"."""
    from mvd_pipeline.envs import get_task_spec

    spec = get_task_spec(task)
    if spec.state_groups and spec.state_dim == state_dim:
        return [(name, int(size)) for name, size in spec.state_groups]
    return [("state", int(state_dim))]


def read_states(path: Path, episodes: Sequence[int]) -> dict[int, np.ndarray]:
    """`observation.state` (L, S) float32 of the given episodes, in frame order (parquet, no images)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from mvd_pipeline.data.decode import column_array, corrupt_file_error
    from mvd_pipeline.data.features import STATE

    wanted = sorted({int(e) for e in episodes})
    parts: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
    for file in sorted((Path(path) / "data").glob("*/*.parquet")):
        try:
            table = pq.read_table(
                file, columns=["episode_index", "frame_index", STATE], filters=[("episode_index", "in", wanted)]
            )
        except (OSError, pa.ArrowException) as e:
            raise corrupt_file_error(file, e) from e
        if len(table) == 0:
            continue
        index = table.column("episode_index").to_numpy()
        frame = table.column("frame_index").to_numpy()
        state = column_array(table.column(STATE), len(table)).astype(np.float32)
        for ep in np.unique(index):
            rows = index == ep
            parts.setdefault(int(ep), []).append((frame[rows], state[rows]))
    out = {}
    for ep in wanted:
        if ep not in parts:
            raise UserError(
                f"episode {ep} has no rows in {path}/data; the dataset is damaged, re-download or re-collect it"
            )
        frame = np.concatenate([f for f, _ in parts[ep]])
        state = np.concatenate([s for _, s in parts[ep]])
        out[ep] = state[np.argsort(frame, kind="stable")]
    return out


def _spread(items: Sequence[int], at_most: int) -> list[int]:
    """At most `at_most` of `items`, evenly spread (all of them when there are few)."""
    items = list(items)
    if at_most <= 0 or len(items) <= at_most:
        return items
    picks = np.linspace(0, len(items) - 1, at_most).round().astype(int)
    return [items[i] for i in dict.fromkeys(picks.tolist())]


# ------------------------------------------------------------------------------------------------
# One probe over view subsets


def probe_subsets(
    agent,
    cache,
    views: Sequence[str],
    fit_eps: Sequence[int],
    score_eps: Sequence[int],
    states: dict[int, np.ndarray],
    groups: Groups,
    each_view: bool = True,
    features: str = "state",
) -> list[dict]:
    """Rows {"subset", "present", "r2": {group: R^2}, "mean", "ridge_c": {group: c}} for each view subset.
    Empty fit_eps: cross-validated over score_eps (`CV_FOLDS`-fold), each scored by a fit on the
    others; ridge_c is then None (each fold picks its own)."""
    subsets = view_subsets(views, each_view)
    order = list(fit_eps) + list(score_eps)

    def load():
        for ep in order:
            data = cache.episode(ep)
            if len(data["action"]) != len(states[ep]):
                raise UserError(
                    f"episode {ep} has {len(data['action'])} cached frames but {len(states[ep])} "
                    "state rows; the dataset is damaged, re-download or re-collect it"
                )
            yield {"images": data["images"], "action": data["action"]}

    feats = episode_features(agent, load(), views, subsets, kind=features)
    rows = []
    n_fit = len(fit_eps)
    for name, present in subsets:
        f = feats[name]
        if n_fit:
            r2, ridge = fit_and_score(
                f[:n_fit], [states[e] for e in fit_eps], f[n_fit:], [states[e] for e in score_eps], groups
            )
            ridge_c = ridge.c
        else:
            r2, ridge_c = cross_validated_r2(f, [states[e] for e in score_eps], groups), None
        rows.append({"subset": name, "present": list(present), "r2": r2, "mean": mean_r2(r2), "ridge_c": ridge_c})
    return rows


def metric_values(rows: list[dict]) -> dict[str, float]:
    """Rows -> flat scalars: probe_r2/<group> (all cameras), probe_r2/<view>/<group> (one camera)."""
    out = {}
    for row in rows:
        base = "probe_r2" if row["subset"] == "all" else f"probe_r2/{row['present'][0]}"
        for group, value in row["r2"].items():
            out[f"{base}/{group}"] = value
        out[f"{base}/mean"] = row["mean"]
    return out


class PretrainProbe:
    """The probe at pretrain's `eval_every`: fit on up to `episodes` training episodes (evenly
    spread), score on up to `episodes` held-out ones, every view subset. States are read once."""

    def __init__(self, cache, dataset_path: Path, train_eps: Sequence[int], held_out: Sequence[int], episodes: int = 8):
        from mvd_pipeline.data.writer import read_info

        self.cache = cache
        self.views = list(cache.views)
        self.groups = dataset_state_groups(read_info(dataset_path))
        self.fit_eps = _spread(sorted(train_eps), episodes)
        self.score_eps = _spread(sorted(held_out), episodes)
        self.states = read_states(dataset_path, self.fit_eps + self.score_eps)

    @classmethod
    def create(cls, cache, dataset_path: Path, train_eps, held_out, episodes: int = 8) -> PretrainProbe | None:
        """None when there is nothing to probe: no state in the dataset, no held-out episode, or off."""
        from mvd_pipeline.data.features import STATE
        from mvd_pipeline.data.writer import read_info

        if episodes <= 0 or not held_out or not train_eps:
            return None
        if STATE not in read_info(dataset_path)["features"]:
            return None
        return cls(cache, dataset_path, train_eps, held_out, episodes)

    def metrics(self, agent) -> dict[str, float]:
        start = time.perf_counter()
        rows = probe_subsets(agent, self.cache, self.views, self.fit_eps, self.score_eps, self.states, self.groups)
        values = metric_values(rows)
        values["probe_seconds"] = time.perf_counter() - start
        return values


# ------------------------------------------------------------------------------------------------
# `mvd probe`: table, JSON, figure


def format_table(rows: list[dict], groups: Groups) -> str:
    names = [g for g, _ in groups] + ["mean"]
    first = max([len("view subset")] + [len(r["subset"]) for r in rows])
    widths = [max(7, len(n)) for n in names]
    lines = ["  ".join([f"{'view subset':<{first}}"] + [f"{n:>{w}}" for n, w in zip(names, widths)])]
    for r in rows:
        values = [r["r2"][g] for g, _ in groups] + [r["mean"]]
        cells = [f"{v:>{w}.3f}" if math.isfinite(v) else f"{'n/a':>{w}}" for v, w in zip(values, widths)]
        lines.append("  ".join([f"{r['subset']:<{first}}"] + cells))
    return "\n".join(lines)


def write_plot(path: Path, rows: list[dict], groups: Groups, title: str) -> Path:
    """Grouped bars: one group of bars per state group (and the mean), one bar per view subset."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [g for g, _ in groups] + ["mean"]
    x = np.arange(len(names))
    width = 0.8 / max(1, len(rows))
    fig, ax = plt.subplots(figsize=(max(5.0, 0.9 * len(names) * max(1, len(rows)) ** 0.5 + 3), 3.4))
    low = 0.0
    for i, r in enumerate(rows):
        values = np.array([r["r2"][g] for g, _ in groups] + [r["mean"]], np.float64)
        shown = np.where(np.isfinite(values), np.maximum(values, -1.0), 0.0)  # R^2 below -1 drawn at -1
        low = min(low, float(shown.min()))
        ax.bar(x + (i - (len(rows) - 1) / 2) * width, shown, width, label=r["subset"])
    ax.axhline(0.0, color="black", lw=0.8)
    ax.set_xticks(
        x, names, rotation=30 if len(names) > 6 else 0, ha="right" if len(names) > 6 else "center", fontsize=8
    )
    ax.set_ylim(min(-0.1, low - 0.05), 1.05)
    ax.set_ylabel("held-out R$^2$" + (" (below -1 drawn at -1)" if low <= -1.0 else ""), fontsize=8)
    ax.set_title(title, fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), title="cameras", title_fontsize=7)
    fig.tight_layout()
    return save_figure_atomic(fig, path)


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def json_safe(value):
    """`value` with every non-finite float as None: strict JSON (no NaN), which every reader parses."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


@dataclass
class ProbeReport:
    summary: dict
    table: str
    json_path: Path
    plot_path: Path


def choose_split(state: dict, path: Path, num_episodes: int) -> tuple[list[int], list[int], str]:
    """(fit episodes, score episodes, where the split comes from): the run's own split when it was
    pretrained on this dataset (episodes added since are scored too). Else no fit episodes: every
    episode is scored by cross-validation (`probe_subsets`), since none is held out from the run."""
    from mvd_pipeline.data.cache import split_episodes

    train_cfg = (state.get("recipe") or {}).get("train") or {}
    fraction = float(train_cfg.get("holdout_fraction", 0.1))
    seed = int(train_cfg.get("seed", 0))
    recorded = state.get("dataset") or {}
    try:
        same = Path(recorded.get("path", "")).resolve() == Path(path).resolve()
    except OSError:
        same = False
    n_run = recorded.get("episodes")
    if same and state.get("kind") == "pretrain" and isinstance(n_run, int) and 2 <= n_run <= num_episodes:
        held = recorded.get("held_out")
        if held is None:
            held = split_episodes(n_run, fraction, seed)[1]
        held = sorted(int(i) for i in held)
        if held:
            fit = [i for i in range(n_run) if i not in set(held)]
            score = held + list(range(n_run, num_episodes))
            return (
                fit,
                score,
                (f"the run's own split (holdout {fraction:g}, seed {seed}): scored on episodes it never trained on"),
            )
    if not same:
        why = "the run was not trained on this dataset: every episode is new to it"
    elif state.get("kind") == "finetune":
        why = "the run trained on every episode of this dataset (finetune), so the scored ones are not unseen"
    elif isinstance(n_run, int) and n_run > num_episodes:
        why = (
            f"the run trained on {n_run} episodes of this dataset and it now has {num_episodes}, so its split "
            "does not apply and the scored ones may not be unseen"
        )
    else:
        why = "the run held out no episodes of this dataset, so the scored ones are not unseen"
    # the fold count is probe_run's: --episodes may score fewer than num_episodes
    return [], list(range(num_episodes)), f"cross-validation over episodes; {why}"


def _limit(fit: list[int], score: list[int], episodes: int | None) -> tuple[list[int], list[int]]:
    """At most `episodes` in all, in the split's proportion, at least one of each."""
    if episodes is None or episodes >= len(fit) + len(score):
        return fit, score
    n_score = min(len(score), max(1, int(round(episodes * len(score) / (len(fit) + len(score))))))
    n_fit = max(1, episodes - n_score)
    return _spread(fit, n_fit), _spread(score, n_score)


def probe_run(
    run: str | Path,
    dataset: str | Path,
    root: Path = Path("datasets"),
    episodes: int | None = None,
    json_out: Path | None = None,
    plot_out: Path | None = None,
    device: str = "cpu",
    show_progress: bool = True,
    features: str = "state",
) -> ProbeReport:
    """`mvd probe`: every check first (one-line UserError, nothing written), then the probe, then the
    JSON and PNG (each written to a temp name and renamed)."""
    from mvd_pipeline.atomic import write_json_atomic
    from mvd_pipeline.data.cache import EpisodeCache
    from mvd_pipeline.data.features import STATE, views_of
    from mvd_pipeline.data.hub import open_dataset
    from mvd_pipeline.data.writer import read_info
    from mvd_pipeline.runs.checkpoint import agent_from_checkpoint, load_checkpoint
    from mvd_pipeline.runs.hub import results_dir

    check_features(features, "--features")  # before anything is loaded
    if episodes is not None and episodes < MIN_EPISODES:
        raise UserError(f"--episodes must be at least {MIN_EPISODES} (fit on some, score on others), not {episodes}")
    checkpoint = load_checkpoint(run)  # a run, checkpoint or model folder, or a Hub model USER/NAME[@revision]
    description = checkpoint.agent_description
    views = list(checkpoint.state["dataset"]["views"])
    path = open_dataset(dataset, root)
    info = read_info(path)
    columns = info["features"]
    if STATE not in columns:
        raise UserError(
            f"{path} has no {STATE} feature, so there is no true state to probe; use a dataset "
            "recorded by `mvd collect`"
        )
    check_views(views, views_of(columns), path.name, "probe with a dataset of the model's task and cameras")
    action_dim = int(np.prod(columns["action"]["shape"])) if "action" in columns else -1
    if action_dim != description["action_dim"]:
        raise UserError(
            f"{path.name} has {action_dim}-dim actions, the model {description['action_dim']}; "
            "probe with a dataset of the model's task"
        )
    total = int(info.get("total_episodes", 0))
    if total < MIN_EPISODES:
        raise UserError(
            f"{path.name} has {total} episode(s); the probe needs at least {MIN_EPISODES} "
            "(fit on some, score on others): collect more"
        )
    fit, score, source = choose_split(checkpoint.state, path, total)
    fit, score = _limit(fit, score, episodes)
    groups = dataset_state_groups(info)
    run_dir = results_dir(run, checkpoint.path)  # a Hub model's: runs/hub/USER/NAME, never the HF cache
    json_path = Path(json_out) if json_out else run_dir / "probe" / f"{path.name}.json"
    plot_path = Path(plot_out) if plot_out else run_dir / "probe" / f"{path.name}.png"
    for target in (json_path, plot_path):
        check_writable(target, "pass another --json/--plot")

    agent = agent_from_checkpoint(checkpoint, device)
    cache = EpisodeCache.load_or_build(path, views=views, image_size=description["image_size"], progress=show_progress)
    states = read_states(path, fit + score)
    start = time.perf_counter()
    rows = probe_subsets(agent, cache, views, fit, score, states, groups, features=features)
    seconds = time.perf_counter() - start
    steps = {"fit": int(sum(len(states[e]) for e in fit)), "score": int(sum(len(states[e]) for e in score))}
    folds = 0 if fit else cv_folds(len(score))  # 0: one fit on the fit episodes
    summary = {
        "run": str(run_dir),
        "checkpoint": str(checkpoint.path),
        "step": checkpoint.step,
        "method": description["method"],
        "fusion": "stack" if agent.world_model.stacked else "poe",
        "dataset": str(path),
        "views": views,
        "groups": [{"name": g, "size": s} for g, s in groups],
        "split": {"fit_episodes": fit, "score_episodes": score, "folds": folds, "steps": steps, "source": source},
        "features": {
            "state": f"(h, z) filtered with posterior modes, {agent.world_model.feat_dim} floats per step",
            "embedding": "the present cameras' image embeddings (in the NCE's score space where there is one), no RSSM",
            "pixels": f"the present cameras' frames average-pooled to {PIXEL_PROBE_SIZE} x {PIXEL_PROBE_SIZE}, "
            "no model",
        }[features],
        "ridge": {
            "standardised": "features and targets, on the fit steps",
            "alpha": "c * fit steps, c picked from "
            + ", ".join(f"{c:g}" for c in RIDGE_C)
            + f" per state group by {INNER_FOLDS}-fold cross-validation over the fit episodes, then refit on all",
        },
        "r2": "1 - SSE/SST per state group, summed over its dimensions and the scored steps",
        "subsets": rows,
        "seconds": round(seconds, 3),
    }
    scored = _count(len(score), "held-out episode") if fit else f"{folds}-fold over {_count(len(score), 'episode')}"
    title = f"{description['method']} step {checkpoint.step} on {path.name}: linear probe of the state, {scored}"
    write_plot(plot_path, rows, groups, title)
    write_json_atomic(json_path, json_safe(summary))
    how = (
        f"ridge fit on {_count(len(fit), 'episode')} ({steps['fit']} steps), R^2 on "
        f"{_count(len(score), 'held-out episode')} ({steps['score']} steps)"
        if fit
        else f"R^2 of {_count(len(score), 'episode')} ({steps['score']} steps), {folds}-fold cross-validation "
        "(each episode scored by a ridge fit on the others)"
    )
    source_of = {"state": "", "embedding": "'s image embeddings", "pixels": "'s cameras' pooled pixels (no model)"}
    header = (
        f"linear probe of {path.name}'s state from {description['method']}{source_of[features]} "
        f"(step {checkpoint.step}): {how}"
    )
    return ProbeReport(
        summary=summary, table=header + "\n" + format_table(rows, groups), json_path=json_path, plot_path=plot_path
    )


__all__ = [
    "CV_FOLDS",
    "FEATURES",
    "MIN_EPISODES",
    "PretrainProbe",
    "ProbeReport",
    "Ridge",
    "choose_split",
    "cross_validated_r2",
    "cv_folds",
    "dataset_state_groups",
    "episode_features",
    "fit_and_score",
    "fit_ridge",
    "format_table",
    "json_safe",
    "mean_r2",
    "metric_values",
    "probe_run",
    "probe_subsets",
    "r2_by_group",
    "read_states",
    "task_state_groups",
    "view_subsets",
    "write_plot",
]
