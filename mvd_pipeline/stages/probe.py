"""`mvd probe`: the linear probe of the true state (`runs/probe.py`) on a run and a dataset, with its
split, table, JSON and picture. Every check comes first (one-line UserError, nothing written)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvd_pipeline.atomic import check_writable, write_json_atomic
from mvd_pipeline.data.cache import EpisodeCache, split_episodes
from mvd_pipeline.data.features import STATE, views_of
from mvd_pipeline.data.hub import open_dataset
from mvd_pipeline.data.writer import read_info
from mvd_pipeline.errors import UserError
from mvd_pipeline.runs.checkpoint import agent_from_checkpoint, load_checkpoint
from mvd_pipeline.runs.hub import results_dir
from mvd_pipeline.runs.probe import (
    PIXEL_PROBE_SIZE,
    check_features,
    dataset_state_groups,
    format_table,
    json_safe,
    probe_subsets,
    read_states,
    spread,
    write_plot,
)
from mvd_pipeline.runs.ridge import INNER_FOLDS, MIN_EPISODES, RIDGE_C, cv_folds
from mvd_pipeline.views import check_views


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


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
    return spread(fit, n_fit), spread(score, n_score)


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
            "fused": "h beside the fused posterior before its mode is taken (class probabilities, or Gaussian "
            "mean and std), h filtered with posterior modes",
            "posteriors": "h beside each present camera's own posterior before the fusion (class probabilities, "
            "or Gaussian mean and std), h filtered with posterior modes",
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
    source_of = {
        "state": "",
        "fused": "'s fused posterior (before its mode)",
        "posteriors": "'s unfused posteriors",
        "embedding": "'s image embeddings",
        "pixels": "'s cameras' pooled pixels (no model)",
    }
    header = (
        f"linear probe of {path.name}'s state from {description['method']}{source_of[features]} "
        f"(step {checkpoint.step}): {how}"
    )
    return ProbeReport(
        summary=summary, table=header + "\n" + format_table(rows, groups), json_path=json_path, plot_path=plot_path
    )
