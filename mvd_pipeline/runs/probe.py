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

The ridge regression and its R^2 are `runs/ridge.py` (pure numpy).

View subsets: "all" cameras, then each camera alone ("<view> only"). PoE methods fuse only the
present views (the fusion mask); stacked baselines get black images for the others: the same path as
`mvd eval --views`.

Used by `stages/probe.py` (`mvd probe`), `PretrainProbe` (pretrain's held-out metrics) and
`cross_validated_r2` (`mvd eval`'s evaluation episodes).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mvd_pipeline.atomic import save_figure_atomic
from mvd_pipeline.data.decode import column_array, corrupt_file_error
from mvd_pipeline.data.features import STATE, state_groups_of
from mvd_pipeline.data.metadata import read_info
from mvd_pipeline.envs import ANGLE_STATE_GROUPS, get_task_spec
from mvd_pipeline.errors import UserError
from mvd_pipeline.runs.ridge import (
    CV_FOLDS,
    Groups,
    Ridge,
    fit_ridge,
    kfold_r2,
    mean_r2,
    r2_by_group,
)

FEATURES = ("state", "fused", "posteriors", "embedding", "pixels")  # what is probed; see episode_features
PIXEL_PROBE_SIZE = 16  # "pixels": frames average-pooled to this size (768 floats a camera)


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

    kind (see FEATURES): "state", the filtered (h, z); "fused", h beside the fused posterior before its
    mode is taken (class probabilities, or Gaussian mean and std), so that what the mode loses shows
    against "state"; "posteriors", h beside each present camera's own posterior before the fusion, so
    that what the fusion loses shows against "fused"; "embedding", the present cameras' image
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

    def subset_experts(per_expert: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
        """(b, t, experts, ...) -> the subset's cameras: PoE experts by `keep`; a stacked model's one expert."""
        return per_expert if wm.stacked else per_expert[:, :, keep]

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
                    e = subset_experts(embed[j], keep)
                    out[name].extend(e[i].reshape(t, -1).numpy() for i in range(b))
                continue
            with agent.autocast():
                h, z, post, _ = wm.rssm.observe(
                    embed, prev.repeat(s, 1, 1), is_first.repeat(s, 1), wm.expert_mask(mask), sample=False
                )
                if kind == "posteriors":  # every expert, unfused: (s*b, t, experts, ...)
                    stats = wm.rssm.expert_posteriors(h, embed)
                else:
                    feat = wm.feat(h, z) if kind == "state" else torch.cat([h, *(p.flatten(2) for p in post)], -1)
                    feat = feat.float().cpu().numpy().reshape(s, b, t, -1)
            if kind == "posteriors":
                experts = (
                    torch.cat([part.flatten(3) for part in stats], -1).float().cpu().reshape(s, b, t, wm.experts, -1)
                )
                deter = h.float().cpu().reshape(s, b, t, -1)
                for j, (keep, (name, _)) in enumerate(zip(keeps, subsets)):
                    e = subset_experts(experts[j], keep)
                    out[name].extend(torch.cat([deter[j, i], e[i].flatten(1)], 1).numpy() for i in range(b))
                continue
            for j, (name, _) in enumerate(subsets):
                out[name].extend(feat[j, i] for i in range(b))
    finally:
        agent.train(was_training)
    return out


def probe_targets(ys: Sequence[np.ndarray], groups: Groups) -> tuple[list[np.ndarray], Groups]:
    """The states the probe scores: every angle group (`envs.ANGLE_STATE_GROUPS`) as the cos and the sin
    of each angle, since a raw angle that wraps puts one pose at two far-apart values."""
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
    """`ridge.kfold_r2` on the probe's targets (`probe_targets`): every episode predicted by a probe fit
    on the others. Needs 2+ episodes."""
    ys, groups = probe_targets(ys, groups)
    return kfold_r2(xs, ys, groups, folds)


# ------------------------------------------------------------------------------------------------
# States from a dataset


def dataset_state_groups(info: dict) -> Groups:
    return state_groups_of(info["features"].get(STATE))


def task_state_groups(task: str, state_dim: int) -> Groups:
    """The task's groups when they describe a `state_dim`-float state, else one group "state"."""
    spec = get_task_spec(task)
    if spec.state_groups and spec.state_dim == state_dim:
        return [(name, int(size)) for name, size in spec.state_groups]
    return [("state", int(state_dim))]


def read_states(path: Path, episodes: Sequence[int]) -> dict[int, np.ndarray]:
    """`observation.state` (L, S) float32 of the given episodes, in frame order (parquet, no images)."""
    # lazy: pyarrow costs ~0.1-0.5 s beyond this module's imports (measured); only reading states needs it
    import pyarrow as pa
    import pyarrow.parquet as pq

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


def spread(items: Sequence[int], at_most: int) -> list[int]:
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
        self.cache = cache
        self.views = list(cache.views)
        self.groups = dataset_state_groups(read_info(dataset_path))
        self.fit_eps = spread(sorted(train_eps), episodes)
        self.score_eps = spread(sorted(held_out), episodes)
        self.states = read_states(dataset_path, self.fit_eps + self.score_eps)

    @classmethod
    def create(cls, cache, dataset_path: Path, train_eps, held_out, episodes: int = 8) -> PretrainProbe | None:
        """None when there is nothing to probe: no state in the dataset, no held-out episode, or off."""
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
    # lazy: matplotlib.pyplot costs ~0.8-1.3 s (measured); only the picture needs it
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


def json_safe(value):
    """`value` with every non-finite float as None: strict JSON (no NaN), which every reader parses."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value
