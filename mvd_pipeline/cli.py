"""The `mvd` command line: thin wrappers that parse, call one stage function and print the result."""

# lazy: each command imports its stage when it runs. A stage loads torch and lerobot: importing every
# command's modules here would take `mvd --help` from ~0.4 s to ~2.9 s (measured 2026-12-18 on a loaded
# 2-core AMD EPYC, docs/design.md "Imports"). What is imported at the top stays light (no torch, no simulator).

from __future__ import annotations

import functools
import shlex
import sys
from pathlib import Path
from typing import Annotated

import typer

from mvd_pipeline.atomic import check_writable, write_json_atomic
from mvd_pipeline.envs import TASKS
from mvd_pipeline.errors import UserError
from mvd_pipeline.image_size import IMAGE_SIZE
from mvd_pipeline.runs.plots import plot_run
from mvd_pipeline.signals import interrupted_exit_code, stop_on_sigterm
from mvd_pipeline.stages.policies import SEGMENT_STEPS
from mvd_pipeline.stages.reproduce.__main__ import main as run_reproduce
from mvd_pipeline.views import parse_views

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="mvd-pipeline: multi-camera LeRobot datasets and Multi-View Dreaming world models.",
)


def _one_line_errors(command):
    """Bad input ends in `error: ...` on one line and exit 2; Ctrl-C in exit 130, SIGTERM (which takes
    the same clean path) in exit 143."""

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        stop_on_sigterm()
        try:
            return command(*args, **kwargs)
        except UserError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(code=e.exit_code) from None
        except KeyboardInterrupt:
            typer.echo("interrupted", err=True)
            raise typer.Exit(code=interrupted_exit_code()) from None

    return wrapper


@app.command()
@_one_line_errors
def collect(
    task: Annotated[str, typer.Argument(help="Task name, e.g. pendulum_dual, reacher_blind, lift.")],
    episodes: Annotated[int, typer.Option(help="Episodes to add to the dataset.")] = 10,
    repo_id: Annotated[
        str | None, typer.Option(help="Dataset id USER/NAME, stored at ROOT/USER/NAME [default: local/TASK].")
    ] = None,
    root: Annotated[Path, typer.Option(help="Datasets root (LeRobot home layout).")] = Path("datasets"),
    policy: Annotated[
        str,
        typer.Option(
            help="Behaviour policy: random, expert (scripted, from the simulator's "
            "state), or a run/checkpoint folder or Hub model USER/NAME or USER/NAME@REVISION (its actor, sampling)."
        ),
    ] = "random",
    noise: Annotated[
        float,
        typer.Option(
            help="Gaussian action noise std added to the expert's or the trained actor's actions (clipped to [-1, 1])."
        ),
    ] = 0.0,
    random_segments: Annotated[
        float,
        typer.Option(
            help=f"Expert only: play this share of each episode's {SEGMENT_STEPS}-step segments with one "
            "held random action, so the data holds misses and reaches beside hits (e.g. 0.5)."
        ),
    ] = 0.0,
    workers: Annotated[int, typer.Option(help="Collect in this many processes, then merge.")] = 1,
    seed: Annotated[int, typer.Option(help="Episode i is played with seed SEED + i.")] = 0,
    video: Annotated[bool, typer.Option("--video/--no-video", help="Store images as mp4 video or PNG.")] = True,
    episode_steps: Annotated[int | None, typer.Option(help="Cap on agent steps per episode.")] = None,
    views: _views_option("Cameras to record, comma-separated [default: the task's].") = None,
    size: Annotated[int, typer.Option(help="Image height = width in pixels.")] = IMAGE_SIZE,
    action_repeat: Annotated[int | None, typer.Option(help="Simulator steps per agent step.")] = None,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
):
    """Record simulator episodes into a LeRobot v3 dataset (appends to an existing one)."""
    from mvd_pipeline.stages.collect import CollectConfig
    from mvd_pipeline.stages.collect import collect as run_collect

    cfg = CollectConfig(
        task=task,
        episodes=episodes,
        repo_id=repo_id or f"local/{task}",
        root=root,
        policy=policy,
        noise=noise,
        random_segments=random_segments,
        workers=workers,
        seed=seed,
        video=video,
        episode_steps=episode_steps,
        size=size,
        action_repeat=action_repeat,
        views=views,
        command=_command(),
    )
    result = run_collect(cfg, show_progress=not quiet)
    typer.echo(
        f"{result.path}: {result.total_episodes} episodes (+{result.episodes_added}), "
        f"{result.frames} new frames at {result.frames_per_second:.1f} frames/s, "
        f"mean return {result.mean_return:.1f}"
    )
    if result.interrupted:
        typer.echo("interrupted: the episode in progress was dropped; run the same command to continue", err=True)
        raise typer.Exit(code=interrupted_exit_code())


@app.command()
@_one_line_errors
def push(
    root: Annotated[
        Path, typer.Argument(help="A run folder (or one checkpoint), or a dataset folder (or the datasets root).")
    ],
    repo_id: Annotated[
        str, typer.Option(help="Hub repo id USER/NAME: a model repository for a run, a dataset one for a dataset.")
    ],
    private: Annotated[bool, typer.Option(help="Create a private repository.")] = False,
    checkpoint: Annotated[
        str | None, typer.Option(help="Run only: the checkpoint to push, step-N (default: the newest).")
    ] = None,
    dry_run: Annotated[
        Path | None,
        typer.Option(metavar="DIR", help="Run only: write the exact folder it would upload into DIR; upload nothing."),
    ] = None,
    with_optimizer: Annotated[
        bool, typer.Option(help="Run only: include the optimiser state (training.safetensors) for exact resumption.")
    ] = False,
    license: Annotated[
        str | None, typer.Option(help="Run only: the model card's license (default: apache-2.0).")
    ] = None,
):
    """Push a run to the Hub as a model repository with a model card, or a dataset (lerobot's push_to_hub)."""
    from mvd_pipeline.runs.hub import push as run_push

    typer.echo(
        run_push(
            root,
            repo_id,
            private=private,
            checkpoint=checkpoint,
            dry_run=dry_run,
            with_optimizer=with_optimizer,
            license=license,
        )
    )


@app.command()
@_one_line_errors
def pull(
    repo_id: Annotated[str, typer.Argument(help="Hub dataset id USER/NAME.")],
    root: Annotated[Path, typer.Option(help="Datasets root; the dataset lands at ROOT/USER/NAME.")] = Path("datasets"),
):
    """Pull a dataset from the Hugging Face Hub into the datasets root."""
    from mvd_pipeline.data.hub import pull_dataset

    typer.echo(pull_dataset(repo_id, root))


def _recipe(
    recipe: str | None,
    method: str | None,
    overrides: list[str],
    resume_run: Path | None = None,
    override: bool = False,
    start_from: str | None = None,
    **flags,
):
    """The recipe file, then --set overrides, then the dedicated flags (the most specific wins). A resumed
    run (`resume_run`, once it has a checkpoint) goes on with the recipe it was started with; what this
    command adds is laid over that one and must agree with it unless `override`. A run started from
    another (`start_from`, finetune --from) takes that run's recipe where no --recipe is named."""
    from mvd_pipeline.config import Recipe, load_recipe, resume_recipe
    from mvd_pipeline.runs.checkpoint import stored_recipe

    settings = {key: value for key, value in flags.items() if value is not None}
    stored = stored_recipe(resume_run) if resume_run is not None else None
    if stored is not None and recipe is None and not method and not overrides and not settings:
        return resume_recipe(stored, None, override, resume_run)
    # Without --recipe, a run's own recipe is the base: the resumed run's, or the one finetune starts from.
    own = stored
    if own is None and start_from is not None and recipe is None:
        own = stored_recipe(start_from, hub=True)
    if recipe is None and own is not None:
        loaded = load_recipe(None, overrides, base=Recipe.from_dict(own), settings=settings)
    else:
        loaded = load_recipe(recipe or "base", overrides, settings=settings)
    if method:
        loaded.method = method
    return loaded if stored is None else resume_recipe(stored, loaded, override, resume_run)


def _views_option(help: str):
    """`--views a,b` parsed once into tuple[str, ...] (None when not given). The annotation is
    `object` because typer cannot declare a tuple-valued single option; the parser gives the type."""
    return Annotated[object, typer.Option(parser=parse_views, metavar="A,B", help=help)]


RunArgument = Annotated[
    str,
    typer.Argument(
        help="A run folder (its newest checkpoint), a checkpoint folder, or a Hub model USER/NAME or "
        "USER/NAME@REVISION (fetched into the Hugging Face cache; offline, a cached one loads)."
    ),
]


def _command() -> str:
    """The command line as typed, stored with a run's checkpoints (the model card's "how it was made")."""
    return shlex.join(["mvd", *sys.argv[1:]])


RecipeOption = Annotated[
    str | None,
    typer.Option(
        help="Recipe name in recipes/ or a TOML path [default: base; with --resume, the run's own; "
        "finetune --from: the pretrained run's]."
    ),
]
OverrideOption = Annotated[
    bool,
    typer.Option(
        help="With --resume: apply --recipe/--set values that differ from the run's own recipe (otherwise refused)."
    ),
]


SetOption = Annotated[
    list[str] | None,
    typer.Option(
        "--set", help="Override a recipe value: section.key=value (repeatable), e.g. --set world_model.deter=512."
    ),
]


@app.command()
@_one_line_errors
def pretrain(
    dataset: Annotated[str, typer.Option(help="Dataset folder, or a Hub repo id USER/NAME (pulled into --root).")],
    out: Annotated[Path, typer.Option(help="Run folder: checkpoints, metrics.jsonl, tensorboard/, pictures/.")],
    method: Annotated[str | None, typer.Option(help="One of the six methods [default: the recipe's].")] = None,
    recipe: RecipeOption = None,
    steps: Annotated[int | None, typer.Option(help="Total gradient updates (train.steps).")] = None,
    resume: Annotated[bool, typer.Option(help="Continue the run in --out from its newest checkpoint.")] = False,
    device: Annotated[str | None, typer.Option(help="auto, cpu or cuda (train.device).")] = None,
    seed: Annotated[int | None, typer.Option(help="train.seed")] = None,
    views: _views_option("Cameras of the dataset to train on, comma-separated (train.views) [default: all].") = None,
    root: Annotated[Path, typer.Option(help="Datasets root for Hub ids.")] = Path("datasets"),
    overrides: SetOption = None,
    override: OverrideOption = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
):
    """Pretrain a world model (and actor-critic) offline on a LeRobot dataset."""
    from mvd_pipeline.stages.pretrain import pretrain as run_pretrain

    loaded = _recipe(
        recipe,
        method,
        overrides or [],
        out if resume else None,
        override,
        **{"train.steps": steps, "train.device": device, "train.seed": seed, "train.views": views},
    )
    result = run_pretrain(dataset, loaded, out, resume=resume, root=root, show_progress=not quiet, command=_command())
    typer.echo(f"run {result.run_dir}: step {result.step}, checkpoint {result.checkpoint}")
    typer.echo(f"metrics {result.metrics}" + (f", pictures {result.pictures[-1]}" if result.pictures else ""))
    if result.interrupted:
        typer.echo("interrupted: checkpoint written; continue with --resume", err=True)
        raise typer.Exit(code=interrupted_exit_code())


@app.command()
@_one_line_errors
def finetune(
    task: Annotated[str, typer.Option(help="Task to act in, e.g. pendulum_dual.")],
    dataset: Annotated[Path, typer.Option(help="Dataset folder ROOT/USER/NAME that fresh episodes are appended to.")],
    out: Annotated[Path, typer.Option(help="Run folder for checkpoints and metrics.")],
    from_run: Annotated[
        str | None,
        typer.Option(
            "--from",
            help="A pretrained run (or checkpoint) folder, or a Hub model USER/NAME or USER/NAME@REVISION, "
            "to start from.",
        ),
    ] = None,
    from_scratch: Annotated[
        bool, typer.Option(help="Start from a fresh model (needs --method or the recipe's).")
    ] = False,
    method: Annotated[str | None, typer.Option(help="Method, with --from-scratch.")] = None,
    env_steps: Annotated[int | None, typer.Option(help="Budget in environment steps (finetune.env_steps).")] = None,
    recipe: RecipeOption = None,
    episode_steps: Annotated[int | None, typer.Option(help="Cap on agent steps per episode.")] = None,
    resume: Annotated[bool, typer.Option(help="Continue the run in --out (same env-step counter).")] = False,
    device: Annotated[str | None, typer.Option(help="auto, cpu or cuda.")] = None,
    seed: Annotated[int | None, typer.Option(help="train.seed")] = None,
    overrides: SetOption = None,
    override: OverrideOption = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
):
    """Train online: act with the actor, append episodes to the dataset, learn in imagination."""
    from mvd_pipeline.stages.finetune import finetune as run_finetune

    loaded = _recipe(
        recipe,
        method,
        overrides or [],
        out if resume else None,
        override,
        start_from=from_run,
        **{
            "finetune.env_steps": env_steps,
            "train.device": device,
            "train.seed": seed,
            "finetune.episode_steps": episode_steps,
        },
    )
    result = run_finetune(
        task,
        out,
        loaded,
        dataset,
        from_run=from_run,
        from_scratch=from_scratch,
        resume=resume,
        show_progress=not quiet,
        command=_command(),
    )
    typer.echo(
        f"run {result.run_dir}: {result.env_steps} env steps, {result.episodes} episodes appended to "
        f"{result.dataset}; checkpoint {result.checkpoint}"
    )
    if result.eval_returns:
        step, value = result.eval_returns[-1]
        typer.echo(f"evaluation return {value:.1f} at env step {step}")
    if result.interrupted:
        typer.echo("interrupted: continue with --resume", err=True)
        raise typer.Exit(code=interrupted_exit_code())


@app.command(name="eval")
@_one_line_errors
def evaluate(
    run: RunArgument,
    task: Annotated[str, typer.Option(help="Task to evaluate on.")],
    episodes: Annotated[int, typer.Option(help="Evaluation episodes (deterministic actor).")] = 10,
    views: _views_option("Cameras the agent may use (a subset of the model's).") = None,
    video: Annotated[Path | None, typer.Option(help="Write an mp4 of the first episode here.")] = None,
    drop_each_view: Annotated[bool, typer.Option(help="Also evaluate with each camera left out in turn.")] = False,
    episode_steps: Annotated[int | None, typer.Option(help="Cap on agent steps per episode.")] = None,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="Summary path [default: RUN/eval/<views>.json].")
    ] = None,
    device: Annotated[str, typer.Option(help="cpu or cuda.")] = "cpu",
    probe: Annotated[
        bool,
        typer.Option(
            "--probe/--no-probe",
            help="Also fit a linear probe of the true state across "
            "the evaluation episodes (probe_r2 in the JSON; needs 2+ episodes).",
        ),
    ] = True,
    baselines: Annotated[
        str | None, typer.Option(help="Also play these reference policies on the same seeds, e.g. random,expert.")
    ] = None,
):
    """Evaluate a trained agent: mean +- std return, a JSON summary, a video, missing-camera study."""
    from mvd_pipeline.stages.evaluate import evaluate_study

    study = evaluate_study(
        run,
        task,
        episodes,
        list(views) if views is not None else None,
        video,
        drop_each_view=drop_each_view,
        baselines=[b for b in (baselines or "").split(",") if b],
        episode_steps=episode_steps,
        device=device,
        probe=probe,
        json_out=json_out,
    )
    for line in study.lines(probe):
        typer.echo(line)


@app.command()
@_one_line_errors
def compare(
    summaries: Annotated[list[Path], typer.Argument(help="`mvd eval --json` summaries of agent A (one per pair).")],
    against: Annotated[
        list[Path],
        typer.Option(help="The summary of agent B for each A, in the same order (repeat the option)."),
    ],
    json_out: Annotated[Path | None, typer.Option("--json", help="Also write the comparison here.")] = None,
):
    """A against B on the same evaluation seeds: the paired difference of returns and its standard error."""
    from mvd_pipeline.stages.compare import compare as compare_evaluations

    if json_out is not None:
        check_writable(json_out, "give --json a path you can write")
    comparison = compare_evaluations(summaries, against)
    for line in comparison.lines():
        typer.echo(line)
    if json_out is not None:
        typer.echo(f"summary {write_json_atomic(json_out, comparison.to_dict())}")


@app.command()
@_one_line_errors
def probe(
    run: RunArgument,
    dataset: Annotated[str, typer.Option(help="Dataset folder or Hub repo id USER/NAME with observation.state.")],
    episodes: Annotated[
        int | None,
        typer.Option(
            help="Use at most N episodes in all (fit + scored, in the split's proportion) [default: every episode]."
        ),
    ] = None,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="JSON path [default: RUN/probe/<dataset>.json].")
    ] = None,
    plot_out: Annotated[
        Path | None, typer.Option("--plot", help="PNG path [default: RUN/probe/<dataset>.png].")
    ] = None,
    root: Annotated[Path, typer.Option(help="Datasets root for Hub ids.")] = Path("datasets"),
    device: Annotated[str, typer.Option(help="cpu or cuda.")] = "cpu",
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
    features: Annotated[
        str,
        typer.Option(
            help="What is probed: state (the filtered latent), fused (h and the fused posterior before its mode "
            "is taken), posteriors (h and each camera's own posterior, before the fusion), embedding (the "
            "encoder's output, no RSSM) or pixels (the frames pooled to "
            "16 x 16, no model)."
        ),
    ] = "state",
):
    """Linear probe of the true state from the model's filtered latent, all cameras and each alone."""
    from mvd_pipeline.stages.probe import probe_run

    report = probe_run(
        run,
        dataset,
        root=root,
        episodes=episodes,
        json_out=json_out,
        plot_out=plot_out,
        device=device,
        show_progress=not quiet,
        features=features,
    )
    typer.echo(report.table)
    typer.echo(f"summary {report.json_path}\nfigure {report.plot_path}")


@app.command()
@_one_line_errors
def diagnose(
    run: RunArgument,
    task: Annotated[str, typer.Option(help="Task to play, e.g. reacher_blind.")],
    what: Annotated[
        str,
        typer.Option(
            help="reach (random steps, then the expert: its real reward against the model's posterior, prior "
            "and actor in imagination), plan (the expert's and the actor's plans, real and as the model rates "
            "them), parked (the actor's settled states: real reward against the reward head), imagination "
            "(windows of real episodes: real reward against the model's), finger (reacher: where the actor puts "
            "the finger) or reward-targets (reacher: the reward head on a dataset's episodes)."
        ),
    ],
    seeds: Annotated[
        int | None,
        typer.Option(help="Episodes, on seeds FIRST_SEED + i (default: reach 20, imagination 4, the others 10)."),
    ] = None,
    first_seed: Annotated[
        int | None, typer.Option(help="Seed of the first episode (default: 1000000, mvd eval's).")
    ] = None,
    horizon: Annotated[
        int | None, typer.Option(help="reach, plan, imagination: imagined steps (default: 15, 30, 15).")
    ] = None,
    steps: Annotated[
        int | None,
        typer.Option(help="parked, imagination, finger: agent steps per episode (default: 100, 300, the task's)."),
    ] = None,
    policy: Annotated[
        str | None, typer.Option(help="imagination: who acts, actor (default), expert or random.")
    ] = None,
    noise: Annotated[float | None, typer.Option(help="imagination: as mvd collect's, for --policy expert.")] = None,
    random_segments: Annotated[
        float | None, typer.Option(help="imagination: as mvd collect's, for --policy expert (e.g. 0.5).")
    ] = None,
    dataset: Annotated[
        str | None, typer.Option(help="reward-targets: a dataset folder or Hub id USER/NAME (new targets).")
    ] = None,
    root: Annotated[Path, typer.Option(help="Datasets root for Hub ids.")] = Path("datasets"),
    json_out: Annotated[Path | None, typer.Option("--json", help="Also write the full result here (JSON).")] = None,
    device: Annotated[str, typer.Option(help="cpu or cuda.")] = "cpu",
):
    """Where the world model is wrong: one diagnostic of a trained agent, measured against the simulator."""
    from mvd_pipeline.runs.probe import json_safe
    from mvd_pipeline.stages.diagnose import diagnose as run_diagnose
    from mvd_pipeline.stages.diagnose import format_report

    if json_out is not None:
        check_writable(json_out, "pass another --json")
    result = run_diagnose(
        run,
        task,
        what,
        seeds,
        first_seed=first_seed,
        horizon=horizon,
        steps=steps,
        policy=policy,
        noise=noise,
        random_segments=random_segments,
        dataset=dataset,
        root=root,
        device=device,
    )
    typer.echo(format_report(result))
    if json_out is not None:
        typer.echo(f"summary {write_json_atomic(json_out, json_safe(result))}")


@app.command()
@_one_line_errors
def plot(
    runs: Annotated[list[Path], typer.Argument(help="Run folders with metrics.jsonl; several are overlaid.")],
    out: Annotated[Path | None, typer.Option(help="PNG path [default: RUN/curves.png for one run].")] = None,
):
    """Draw learning curves (losses, NCE and its accuracy, returns) from metrics.jsonl, one line per run."""
    typer.echo(plot_run(runs, out))


@app.command()
@_one_line_errors
def tasks():
    """List the tasks with their cameras, action size and control rate."""
    for spec in TASKS.values():
        typer.echo(
            f"{spec.name:16s} views={','.join(spec.default_views):22s} (all: {','.join(spec.views)}) "
            f"action={spec.action_dim} fps={spec.fps():g}  {spec.description}"
        )


@app.command(
    context_settings={"allow_extra_args": True, "ignore_unknown_options": True, "help_option_names": []},
    add_help_option=False,
)
def reproduce(ctx: typer.Context):
    """Run Table 1's cells under a profile and write its tables and figures (`mvd reproduce --help`)."""
    raise typer.Exit(code=run_reproduce(list(ctx.args)))  # its own parser reads each option once


def main() -> None:  # pragma: no cover - console entry
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
