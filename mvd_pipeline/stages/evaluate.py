"""`mvd eval`: returns of a trained agent, a JSON summary, a video, and the missing-camera study.

The environment renders every camera the model was trained on; `present` names the ones the agent
may use. Multi-view (PoE) methods fuse only the present views (the fusion mask); the stacked-view
baselines get black images for the missing ones. `--drop-each-view` evaluates all views, then each
view left out in turn: the robustness study no published Multi-View Dreaming system reports.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from mvd_pipeline.atomic import replacing, write_json_atomic
from mvd_pipeline.envs import get_task_spec, make_env
from mvd_pipeline.errors import UserError
from mvd_pipeline.runs.checkpoint import (
    agent_from_checkpoint,
    check_model_task,
    env_settings,
    load_checkpoint,
    resolve_checkpoint,
)
from mvd_pipeline.runs.hub import results_dir
from mvd_pipeline.runs.probe import cross_validated_r2, task_state_groups
from mvd_pipeline.runs.ridge import MIN_EPISODES, cv_folds, mean_r2
from mvd_pipeline.stages.agent_policy import AgentPolicy
from mvd_pipeline.stages.policies import POLICIES, make_policy
from mvd_pipeline.stages.rollout import play_episode
from mvd_pipeline.views import check_views

EVAL_SEED = 1_000_000  # evaluation episodes use seeds no collection run reaches by default


@dataclass
class EvalResult:
    task: str
    checkpoint: str
    step: int
    method: str
    views: list[str]
    present: list[str]
    returns: list[float] = field(default_factory=list)
    video: str | None = None
    probe_r2: dict[str, float | None] | None = None  # linear probe of the state, per group (None: not run)
    probe_note: str | None = None  # how it was computed, or why it was skipped
    action_repeat: int | None = None  # the checkpoint's (None: the task's default)
    seed: int = EVAL_SEED  # episode i was played on seed + i: what `mvd compare` pairs on
    episode_steps: int | None = None  # the cap on agent steps (None: the task's full episode)

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std(self) -> float:
        return float(np.std(self.returns))

    def to_dict(self) -> dict:
        return {**asdict(self), "mean": self.mean, "std": self.std, "episodes": len(self.returns)}


def check_task_views(task: str, views: list[str]) -> None:
    check_views(views, get_task_spec(task).views, f"task {task!r}", "evaluate on the task the model was trained for")


def write_video(path: Path, frames: list[np.ndarray], fps: int) -> Path:
    """H.264 mp4 (yuv420p, playable everywhere) through PyAV; written to a temp name, then renamed."""
    import av  # lazy: PyAV only for a video; `mvd eval` without --video never needs it

    height, width = frames[0].shape[:2]
    with replacing(path) as tmp, av.open(str(tmp), mode="w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.options = {"crf": "18"}
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def _video_frames(episode, views: list[str], present: list[str], reconstructions: list[np.ndarray]) -> list[np.ndarray]:
    """Per step: the cameras side by side (absent ones black), then each view reconstructed from the
    fused latent; upscaled 2x (nearest) for viewing."""
    frames = []
    for t, recon in enumerate(reconstructions):
        cams = [episode.images[v][t] if v in present else np.zeros_like(episode.images[v][t]) for v in views]
        row = np.concatenate(cams + list(recon), axis=1)
        frames.append(np.repeat(np.repeat(row, 2, axis=0), 2, axis=1))
    return frames


def evaluate_agent(
    agent,
    task: str,
    views: list[str],
    episodes: int,
    present: list[str] | None = None,
    seed: int = EVAL_SEED,
    episode_steps: int | None = None,
    video: Path | None = None,
    action_repeat: int | None = None,
    probe_data: list | None = None,
) -> tuple[list[float], str | None]:
    """Deterministic-actor returns over `episodes` (episode i on seed `seed + i`, its posterior samples
    too); optionally a video of the first episode.

    probe_data: a list that gets (features (L, F), true states (L, S)) of every episode appended (the
    policy's filtered (h, z) per step and `StepResult.state`), for the linear state probe."""
    check_task_views(task, views)
    present = list(views) if present is None else present
    env = make_env(  # at the model's image size
        task, size=agent.image_size, views=views, seed=seed, episode_steps=episode_steps, action_repeat=action_repeat
    )
    try:
        policy = AgentPolicy(
            agent,
            views,
            deterministic=True,
            present=present,
            record_reconstructions=video is not None,
            record_features=probe_data is not None,
        )
        returns, video_path = [], None
        for i in range(episodes):
            episode = _play_seeded(env, policy, agent, seed + i)
            returns.append(episode.episode_return)
            if probe_data is not None:
                probe_data.append((np.stack(policy.features), np.asarray(episode.state, np.float32)))
            if i == 0 and video is not None:
                fps = int(round(get_task_spec(task).fps(env.action_repeat)))
                video_path = str(
                    write_video(Path(video), _video_frames(episode, views, present, policy.reconstructions), fps)
                )
                policy.record_reconstructions = False
        return returns, video_path
    finally:
        env.close()


def _play_seeded(env, policy, agent, seed: int):
    """One episode whose posterior samples come from torch seeded with the episode seed, so an evaluation
    is a pure function of the model and the seeds (the same returns in any process, from a run folder
    or a Hub model); the caller's RNG (a finetune's) is left as it was."""
    cuda = [agent.device.index or 0] if agent.device.type == "cuda" else []
    with torch.random.fork_rng(devices=cuda):
        torch.manual_seed(seed)
        return play_episode(env, policy, seed=seed)


def evaluate(
    run: str | Path,
    task: str,
    episodes: int = 10,
    present: list[str] | None = None,
    video: Path | None = None,
    seed: int = EVAL_SEED,
    episode_steps: int | None = None,
    device: str = "cpu",
    probe: bool = True,
) -> EvalResult:
    """probe: also fit a linear probe of the true state across the evaluation episodes
    (`probe_state`); needs 2+ episodes, else skipped with a note."""
    if episodes < 1:
        raise UserError(f"--episodes must be at least 1, not {episodes}")
    checkpoint = load_checkpoint(run)  # a run, checkpoint or model folder, or a Hub model USER/NAME[@revision]
    views = list(checkpoint.state["dataset"]["views"])
    check_model_task(checkpoint, task, "evaluate on the task the model was trained for")
    if present is not None:
        present = list(check_views(present, views, "the model", "--views names a subset of them"))
    agent = agent_from_checkpoint(checkpoint, device)
    agent.eval()
    action_repeat = env_settings(checkpoint, task)["action_repeat"]
    probe_data: list | None = [] if probe else None
    returns, video_path = evaluate_agent(
        agent, task, views, episodes, present, seed, episode_steps, video, action_repeat, probe_data=probe_data
    )
    probe_r2, probe_note = probe_state(task, probe_data) if probe else (None, "off (--no-probe)")
    return EvalResult(
        task=task,
        checkpoint=str(checkpoint.path),
        step=checkpoint.step,
        method=checkpoint.agent_description["method"],
        views=views,
        present=list(present or views),
        returns=returns,
        video=video_path,
        probe_r2=probe_r2,
        probe_note=probe_note,
        action_repeat=action_repeat,
        seed=seed,
        episode_steps=episode_steps,
    )


def probe_state(task: str, data: list) -> tuple[dict[str, float | None] | None, str]:
    """R^2 per state group of a ridge probe from the policy's filtered (h, z) to the true state,
    cross-validated over the evaluation episodes (each predicted by a fit on the others)."""
    if len(data) < MIN_EPISODES:
        return None, (
            f"skipped: the probe needs at least {MIN_EPISODES} evaluation episodes (fit on some, "
            f"score on others), not {len(data)}"
        )
    groups = task_state_groups(task, data[0][1].shape[1])
    folds = cv_folds(len(data))
    r2 = cross_validated_r2([f for f, _ in data], [s for _, s in data], groups)
    r2["mean"] = mean_r2(r2)
    note = (
        f"ridge from the policy's filtered (h, z) to the state, {folds}-fold cross-validation over "
        f"{len(data)} episodes (each scored by a fit on the others); R^2 = 1 - SSE/SST per group"
    )
    return {k: (float(v) if np.isfinite(v) else None) for k, v in r2.items()}, note


def baseline_returns(
    task: str,
    policy: str,
    episodes: int,
    seed: int = EVAL_SEED,
    episode_steps: int | None = None,
    action_repeat: int | None = None,
    views: list[str] | None = None,
) -> list[float]:
    """Returns of a reference policy (`random`, `expert`) on the same seeds and episode settings as an
    evaluated agent: the numbers every claim of learning stands beside."""
    if policy not in POLICIES:
        raise UserError(f"unknown baseline {policy!r}; known: {', '.join(POLICIES)}")
    env = make_env(task, views=views, seed=seed, episode_steps=episode_steps, action_repeat=action_repeat)
    try:
        actor = make_policy(policy, env)
        return [play_episode(env, actor, seed=seed + i).episode_return for i in range(episodes)]
    finally:
        env.close()


@dataclass
class EvalStudy:
    """`mvd eval`'s whole answer: the agent with the cameras asked for (and with each left out), the
    reference policies on the same seeds, and where the JSON summary went."""

    task: str
    results: list[EvalResult]
    baselines: dict[str, dict]
    path: Path

    def lines(self, probe: bool = True) -> list[str]:
        out = []
        for r in self.results:
            out.append(
                f"{r.method} on {self.task}, views {','.join(r.present):24s} return {r.mean:8.1f} +- {r.std:6.1f} "
                f"over {len(r.returns)} episodes"
            )
            if r.probe_r2:
                out.append(
                    "  state probe R^2: "
                    + ", ".join(f"{k} {'n/a' if v is None else f'{v:.3f}'}" for k, v in r.probe_r2.items())
                )
        for name, b in self.baselines.items():
            out.append(
                f"{name + ' policy':12s} on {self.task}, same seeds {'':17s} return {b['mean']:8.1f} +- "
                f"{b['std']:6.1f} over {len(b['returns'])} episodes"
            )
        first = self.results[0]
        if probe and first.probe_r2 is None:
            out.append(f"state probe {first.probe_note}")
        if first.video:
            out.append(f"video {first.video}")
        out.append(f"summary {self.path}")
        return out


def evaluate_study(
    run: str | Path,
    task: str,
    episodes: int = 10,
    present: list[str] | None = None,
    video: Path | None = None,
    drop_each_view: bool = False,
    baselines: list[str] = (),
    episode_steps: int | None = None,
    device: str = "cpu",
    probe: bool = True,
    json_out: Path | None = None,
) -> EvalStudy:
    """`mvd eval`: `evaluate` with the cameras in `present` (None: all), then with each camera left out
    (`drop_each_view`), and the `baselines` policies on the same seeds; the summary is written
    atomically to `json_out` (default RUN/eval/TASK-VIEWS.json; for a Hub model runs/hub/USER/NAME/eval/)."""
    unknown = [b for b in baselines if b not in POLICIES]
    if unknown:
        raise UserError(f"unknown baseline {unknown[0]!r} in --baselines; known: {', '.join(POLICIES)}")
    settings = dict(episode_steps=episode_steps, device=device, probe=probe)
    checkpoint = resolve_checkpoint(run)  # once: every evaluation below reads the same files
    results = [evaluate(checkpoint, task, episodes, present, video, **settings)]
    if drop_each_view:
        for dropped in results[0].views:
            keep = [v for v in results[0].views if v != dropped]
            if keep:
                results.append(evaluate(checkpoint, task, episodes, keep, None, **settings))
    reference = {}
    for name in baselines:
        returns = baseline_returns(
            task,
            name,
            episodes,
            episode_steps=episode_steps,
            views=results[0].views,
            action_repeat=results[0].action_repeat,
        )
        reference[name] = {"returns": returns, "mean": float(np.mean(returns)), "std": float(np.std(returns))}
    summary = {"task": task, "results": [r.to_dict() for r in results], "baselines": reference}
    views = "all" if present is None else "+".join(present)
    path = write_json_atomic(json_out or results_dir(run, checkpoint) / "eval" / f"{task}-{views}.json", summary)
    return EvalStudy(task, results, reference, path)
