"""`mvd finetune`: online Dreamer-style training with fresh rollouts appended to the dataset.

Loop (budgets in environment steps after action repeat, like the paper's curves):
  act in the real environment with the actor (sampling, optional noise) while filtering the
  fused posterior online -> every `train_every` env steps `updates_per_train` learner updates
  (world model, then actor-critic in imagination) on windows sampled from the dataset's cache ->
  every finished episode is spooled and appended to the LeRobot dataset by the background writer,
  and appended to the cache, so the sampler sees it at once without decoding anything again ->
  evaluation episodes with the deterministic actor every `eval_every` env steps -> checkpoints at
  episode ends every `checkpoint_every` env steps, every `train.checkpoint_minutes` of wall-clock and on
  Ctrl-C or SIGTERM; `--resume` continues the env-step counter.

Process layout: the learner in the main process; the actor (the simulator and a copy of the agent)
in its own, one training phase ahead, so the simulator steps while the learner updates
(stages/actor.py); the dataset writer in a third. The two helpers run at the lowest CPU priority, on
what the learner leaves idle. The prefill and the evaluation episodes play in the main process.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from mvd_pipeline.config import Recipe
from mvd_pipeline.data.cache import EpisodeCache, dataset_image_size
from mvd_pipeline.data.decode import stored_image_size
from mvd_pipeline.data.features import image_key
from mvd_pipeline.data.location import repo_id_of
from mvd_pipeline.data.metadata import check_metadata, is_lerobot_dataset, read_info
from mvd_pipeline.data.sampler import SequenceSampler
from mvd_pipeline.data.writer import BackgroundDatasetWriter
from mvd_pipeline.envs import get_task_spec, make_env
from mvd_pipeline.errors import UserError
from mvd_pipeline.image_size import IMAGE_SIZE
from mvd_pipeline.models import Learner, build_agent
from mvd_pipeline.progress import StepProgress, console
from mvd_pipeline.runs.checkpoint import (
    check_model_task,
    check_same_model,
    env_settings,
    latest_checkpoint,
    load_checkpoint,
    restore_learner,
    resume_point,
    run_folder_lock,
    save_checkpoint,
)
from mvd_pipeline.runs.metrics_log import MetricsLog
from mvd_pipeline.stages.actor import ActorProcess
from mvd_pipeline.stages.common import (
    check_finite,
    checkpoint_due,
    dataset_spec_for_env,
    precision_note,
    progress_info,
    resolve_device,
)
from mvd_pipeline.stages.evaluate import evaluate_agent
from mvd_pipeline.stages.policies import RandomPolicy
from mvd_pipeline.stages.rollout import play_episode


@dataclass
class FinetuneResult:
    run_dir: Path
    env_steps: int
    episodes: int
    dataset: Path
    checkpoint: Path | None
    eval_returns: list[tuple[int, float]]
    interrupted: bool = False


def _start(
    task: str,
    out: Path,
    recipe: Recipe,
    from_run: str | Path | None,
    from_scratch: bool,
    resume: bool,
    device: torch.device,
    dataset: Path,
):
    """(learner, views, counters, action repeat, commands) from a resumed finetune run, a pretrained run, or
    scratch. A fresh model is built at the dataset's image size (the paper's 64 for a new dataset); the action
    repeat is the source run's (None: the task's own); commands: those that made the source."""
    previous = resume_point(out, resume)
    if previous is not None:
        source = load_checkpoint(previous)
        if source.state.get("kind") != "finetune":
            raise UserError(f"{out} holds a {source.state.get('kind')} run, not a finetune run; choose another --out")
    elif from_run is not None:
        source = load_checkpoint(from_run)
    elif from_scratch:
        source = None
    else:
        raise UserError("say where the model comes from: --from runs/NAME (a pretrained run) or --from-scratch")
    if source is None:
        views = list(get_task_spec(task).default_views)
        agent = build_agent(
            recipe.method,
            len(views),
            get_task_spec(task).action_dim,
            dataset_image_size(dataset, views) if is_lerobot_dataset(dataset) else IMAGE_SIZE,
            dataclasses.replace(recipe.agent, device=str(device)),
        )
        return Learner(agent), views, {"env_steps": 0, "episodes": 0, "updates": 0}, None, []
    views = list(source.state["dataset"]["views"])
    check_model_task(source, task, "finetune on the task it was trained for")
    # The model the recipe describes (a resumed run's own, or the pretrained run's recipe with this
    # command's values over it): its learning settings apply, its sizes must be the checkpoint's.
    described = source.agent_description
    agent = build_agent(
        described["method"],
        described["num_views"],
        described["action_dim"],
        described["image_size"],
        dataclasses.replace(recipe.agent, device=str(device)),
    )
    if previous is not None:
        check_same_model(agent, source, f"resume {out}")
    else:
        check_same_model(
            agent,
            source,
            f"finetune from {from_run}",
            "a pretrained model keeps its sizes: drop those --recipe/--set values, or use --from-scratch",
        )
    learner = Learner(agent)
    restore_learner(learner, source)
    counters = source.state.get("counters", {"env_steps": 0, "episodes": 0, "updates": source.step})
    commands = list(source.state.get("commands", []))
    return learner, views, dict(counters), env_settings(source, task)["action_repeat"], commands


def finetune(
    task: str,
    out: Path,
    recipe: Recipe,
    dataset: Path,
    from_run: str | Path | None = None,
    from_scratch: bool = False,
    resume: bool = False,
    show_progress: bool = True,
    command: str | None = None,
) -> FinetuneResult:
    """Act in `task`, append episodes to `dataset`, train; into the run folder `out` (held locked). `from_run`:
    a run or checkpoint folder, or a Hub model USER/NAME[@revision]. `command`: the command line, stored with
    the checkpoints after those that made the source run."""
    with run_folder_lock(Path(out)):
        return _finetune(task, Path(out), recipe, dataset, from_run, from_scratch, resume, show_progress, command)


def _finetune(
    task: str,
    out: Path,
    recipe: Recipe,
    dataset: Path,
    from_run: str | Path | None,
    from_scratch: bool,
    resume: bool,
    show_progress: bool,
    command: str | None = None,
) -> FinetuneResult:
    ft, train = recipe.finetune, recipe.train
    get_task_spec(task)
    if ft.env_steps < 1 or ft.train_every < 1:
        raise UserError("finetune.env_steps and finetune.train_every must be at least 1")
    if not 0.0 <= ft.online_fraction <= 1.0:
        raise UserError(f"finetune.online_fraction must be between 0 and 1, not {ft.online_fraction}")
    out, dataset = Path(out), Path(dataset)
    if is_lerobot_dataset(dataset):
        check_metadata(dataset)  # before any model or simulator starts
    device = resolve_device(train.device)
    torch.manual_seed(train.seed)  # a source checkpoint's RNG replaces it (one pushed without it keeps this)
    learner, views, counters, action_repeat, commands = _start(
        task, out, recipe, from_run, from_scratch, resume, device, dataset
    )
    agent = learner.agent
    # The recipe stored with the checkpoints holds the model actually trained (a --from run's own), so a
    # resume rebuilds exactly that one.
    recipe = dataclasses.replace(recipe, method=agent.method, agent=agent.config)
    episode_steps = ft.episode_steps or None
    # The environment renders at the size the dataset stores (the model's for a new one), so new episodes
    # keep its schema; the policy and the cache resize them to the model's size, as pretraining's cache
    # did (a 48-pixel dataset trains a 64-pixel model). It steps at the data's action repeat.
    stored = read_info(dataset)["features"] if is_lerobot_dataset(dataset) else {}
    render_size = stored_image_size(stored, views, dataset.name) or agent.image_size
    env_settings = dict(
        size=render_size, action_repeat=action_repeat, views=views, seed=train.seed, episode_steps=episode_steps
    )
    env = make_env(task, **env_settings)  # the prefill's and the dataset spec's; the actor makes its own
    # Keep the storage kind (video or PNG images) of an existing dataset; new ones store video.
    video = not stored or any(stored.get(image_key(v), {}).get("dtype") == "video" for v in views)
    spec = dataset_spec_for_env(task, env, dataset, repo_id_of(dataset), video=video)

    log = MetricsLog(out)
    eval_returns: list[tuple[int, float]] = []
    last = None
    interrupted = False
    extra = None
    # What a checkpoint may claim: the env steps and episodes that are in the dataset (an episode in
    # progress is dropped on a stop), and every update made so far.
    stored = dict(counters)
    saved = {"updates": counters["updates"], "at": time.perf_counter()}

    def checkpoint() -> Path:
        state = {**extra, "counters": {**stored, "updates": counters["updates"]}}
        path = save_checkpoint(out, counters["updates"], learner, state, keep=train.keep_checkpoints)
        saved.update(updates=counters["updates"], at=time.perf_counter())
        return path

    try:
        # Prefill: random episodes until the dataset holds some (from scratch on a new dataset).
        with BackgroundDatasetWriter(spec) as writer:
            missing = max(0, ft.prefill_episodes - writer.next_episode_index)
            random_policy = RandomPolicy(env)
            for _ in range(missing):
                episode = play_episode(env, random_policy, seed=train.seed + writer.next_episode_index)
                writer.submit(episode)
        cache = EpisodeCache.load_or_build(dataset, views=views, image_size=agent.image_size, progress=show_progress)
        if cache.action_dim != agent.action_dim:
            raise UserError(f"dataset {dataset} has {cache.action_dim}-dim actions, the model {agent.action_dim}")
        sampler = SequenceSampler(
            cache,
            train.batch_size,
            train.seq_len,
            seed=train.seed + counters["env_steps"],
            device=device,
            prefetch=0,
            recent_fraction=ft.online_fraction,
            recent_from=cache.num_episodes - counters["episodes"],  # the first episode this run collected
        )
        extra = {
            "recipe": recipe.to_dict(),
            "kind": "finetune",
            "task": task,
            "env": {"action_repeat": env.action_repeat, "episode_steps": env.episode_steps},
            "dataset": {
                "path": str(dataset),
                "views": views,
                "image_size": agent.image_size,
                "action_dim": agent.action_dim,
            },
            "commands": commands + [command] * bool(command),
        }
        next_eval = (counters["env_steps"] // ft.eval_every + 1) * ft.eval_every
        next_checkpoint = (counters["env_steps"] // ft.checkpoint_every + 1) * ft.checkpoint_every
        console.print(
            f"finetune {agent.method} on {task} (views {','.join(views)}) from env step "
            f"{counters['env_steps']}; episodes appended to {dataset}; run {out}" + precision_note(agent)
        )
        start, first_step = time.perf_counter(), counters["env_steps"]
        # wall-clock seconds inside learner updates (sampling included) since the last episode's end
        clock = {"updates": 0.0, "since": start}
        metrics: dict[str, float] = {}
        with (
            BackgroundDatasetWriter(spec) as writer,
            ActorProcess(
                task,
                env_settings,
                agent,
                views,
                ft.exploration_noise,
                seed=train.seed,
                first_episode=writer.next_episode_index,
                env_steps=counters["env_steps"],
            ) as actor,
            StepProgress(
                f"finetune {agent.method}",
                total=ft.env_steps,
                start=counters["env_steps"],
                enabled=show_progress,
                unit="env step",
            ) as bar,
        ):
            # Training phases at every multiple of train_every env steps; the actor plays the next
            # phase's steps while this one's updates run (stages/actor.py).
            actor.allow((counters["env_steps"] // ft.train_every + 1) * ft.train_every)
            while True:
                message = actor.receive()
                if message[0] == "steps":
                    counters["env_steps"] = message[1]
                    actor.allow(counters["env_steps"] + ft.train_every)
                    began = time.perf_counter()
                    for _ in range(ft.updates_per_train):
                        metrics = learner.update(sampler.sample())
                        counters["updates"] += 1
                        check_finite(metrics, counters["updates"], last)
                    clock["updates"] += time.perf_counter() - began
                    actor.publish(agent)
                    if checkpoint_due(train.checkpoint_minutes, saved["at"]):
                        last = checkpoint()  # by wall-clock, mid-episode: a kill -9 loses at most this much
                    bar.update(counters["env_steps"], progress_info(metrics), updates=counters["updates"])
                    continue
                _, counters["env_steps"], episode = message
                writer.submit(episode)
                cache.append_episode(episode)
                counters["episodes"] += 1
                stored = {**counters}
                log.write(
                    counters["env_steps"],
                    {
                        "episode_return": episode.episode_return,
                        "episode_length": len(episode),
                        **metrics,
                        "env_steps_per_s": (counters["env_steps"] - first_step) / (time.perf_counter() - start),
                        # the share of the wall-clock since the last episode's end spent learning; the
                        # rest is waiting for the actor, writing episodes and evaluating
                        "update_share": clock["updates"] / (time.perf_counter() - clock["since"]),
                    },
                )
                clock.update(updates=0.0, since=time.perf_counter())
                info = {"return": episode.episode_return, **progress_info(metrics)}
                bar.update(counters["env_steps"], info, updates=counters["updates"])
                out_of_time = ft.max_minutes > 0 and time.perf_counter() - start > 60 * ft.max_minutes
                done = counters["env_steps"] >= ft.env_steps or out_of_time
                if counters["env_steps"] >= next_eval or done:
                    returns, _ = evaluate_agent(
                        agent,
                        task,
                        views,
                        ft.eval_episodes,
                        episode_steps=episode_steps,
                        seed=10_000_000 + counters["env_steps"],
                        action_repeat=env.action_repeat,
                    )
                    mean = sum(returns) / len(returns)
                    eval_returns.append((counters["env_steps"], mean))
                    log.write(
                        counters["env_steps"],
                        {
                            "return": mean,
                            "return_std": float(torch.tensor(returns).std(unbiased=False)) if len(returns) > 1 else 0.0,
                        },
                        prefix="eval",
                    )
                    next_eval += ft.eval_every * max(
                        1, math.ceil((counters["env_steps"] - next_eval + 1) / ft.eval_every)
                    )
                if counters["env_steps"] >= next_checkpoint or done:
                    last = checkpoint()
                    next_checkpoint += ft.checkpoint_every * max(
                        1, math.ceil((counters["env_steps"] - next_checkpoint + 1) / ft.checkpoint_every)
                    )
                if out_of_time:
                    console.print(
                        f"finetune: time limit of {ft.max_minutes:g} min reached at env step {counters['env_steps']}"
                    )
                if done:
                    break
    except KeyboardInterrupt:
        interrupted = True  # finished episodes are in the dataset (the writer drained on the way out)
        if extra is not None and counters["updates"] > saved["updates"]:
            last = checkpoint()
    finally:
        env.close()
        log.close()
    return FinetuneResult(
        run_dir=out,
        env_steps=counters["env_steps"],
        episodes=counters["episodes"],
        dataset=dataset,
        checkpoint=last or latest_checkpoint(out),
        eval_returns=eval_returns,
        interrupted=interrupted,
    )
