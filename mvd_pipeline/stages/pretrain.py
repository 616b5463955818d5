"""`mvd pretrain`: a LeRobot dataset -> a world model (and actor-critic) checkpoint, offline.

dataset -> episode cache (decoded once, memory-mapped) -> sequence sampler -> Learner.update
-> metrics (JSONL + TensorBoard), held-out metrics and the Fig. 8 picture every `eval_every`,
checkpoints every `checkpoint_every` (atomic, newest kept), `--resume` from the newest.

Data-parallel: started under `torchrun --nproc-per-node N`, every rank samples its own batches
(seed + rank), gradients are averaged with one all-reduce per optimiser step (gloo on CPU, NCCL on
CUDA), rank 0 logs and writes checkpoints. The learner calls loss methods rather than a module's
forward, so instead of wrapping it in `DistributedDataParallel` we average the gradients ourselves
before clipping: the same arithmetic as DDP, one flat all-reduce per optimiser.
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed

from mvd_pipeline.config import Recipe
from mvd_pipeline.data.cache import EpisodeCache, dataset_image_size, split_episodes
from mvd_pipeline.data.hub import open_dataset
from mvd_pipeline.data.sampler import SequenceSampler
from mvd_pipeline.errors import UserError
from mvd_pipeline.models import Learner, build_agent, get_method
from mvd_pipeline.models.agent import metric_values
from mvd_pipeline.models.methods import min_views
from mvd_pipeline.progress import StepProgress, console
from mvd_pipeline.runs.checkpoint import (
    check_same_model,
    load_checkpoint,
    restore_learner,
    resume_point,
    run_folder_lock,
    save_checkpoint,
)
from mvd_pipeline.runs.diagnostics import held_out_metrics, reconstruction_figure
from mvd_pipeline.runs.metrics_log import MetricsLog
from mvd_pipeline.runs.probe import PretrainProbe
from mvd_pipeline.stages.common import (
    check_finite,
    checkpoint_due,
    precision_note,
    progress_info,
    resolve_device,
)


@dataclass
class PretrainResult:
    run_dir: Path
    step: int
    checkpoint: Path | None
    metrics: Path
    pictures: list[Path]
    interrupted: bool = False


# ---------------------------------------------------------------------------------------------
# torch.distributed


@dataclass
class Distributed:
    rank: int = 0
    world: int = 1
    device: str = "cpu"  # where collective tensors live (NCCL needs CUDA ones)

    @property
    def main(self) -> bool:
        return self.rank == 0

    def average_gradients(self, params: list[torch.nn.Parameter]) -> None:
        """One flat all-reduce: every rank ends with the mean gradient (what DDP computes)."""
        if self.world == 1:
            return
        grads = [p.grad for p in params if p.grad is not None]
        if not grads:
            return
        flat = torch.cat([g.reshape(-1) for g in grads])
        torch.distributed.all_reduce(flat)
        flat /= self.world
        offset = 0
        for g in grads:
            g.copy_(flat[offset : offset + g.numel()].view_as(g))
            offset += g.numel()

    def parameter_checksums(self, module: torch.nn.Module) -> list[float]:
        """Every rank's sum of |parameters| (gathered): equal on all ranks when they stay in sync."""
        local = float(sum(p.detach().double().abs().sum() for p in module.parameters()))
        if self.world == 1:
            return [local]
        gathered: list[float] = [0.0] * self.world
        torch.distributed.all_gather_object(gathered, local)
        return gathered

    def any(self, flag: bool) -> bool:
        """True on every rank when it is True on any (a stop decided by one rank's clock)."""
        value = torch.tensor([float(flag)], device=self.device)
        torch.distributed.all_reduce(value, op=torch.distributed.ReduceOp.MAX)
        return bool(value.item())

    def broadcast_parameters(self, module: torch.nn.Module) -> None:
        if self.world == 1:
            return
        for tensor in list(module.parameters()) + list(module.buffers()):
            torch.distributed.broadcast(tensor.data, src=0)


def init_distributed(device: torch.device) -> Distributed:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Distributed()
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Distributed(rank=torch.distributed.get_rank(), world=torch.distributed.get_world_size(), device=str(device))


# ---------------------------------------------------------------------------------------------


def _update(learner, batch: dict, train_behavior: bool, warm_start: bool) -> dict[str, float]:
    if warm_start:
        return learner.train_encoder(batch)
    if train_behavior:
        return learner.update(batch)
    learner.agent.train()
    _, metrics = learner.train_world_model(batch)
    return metric_values(metrics)


def pretrain(
    dataset: str | Path,
    recipe: Recipe,
    out: Path,
    resume: bool = False,
    root: Path = Path("datasets"),
    show_progress: bool = True,
    command: str | None = None,
) -> PretrainResult:
    """Train `recipe` on `dataset` into the run folder `out` (held locked for the whole run). `command`: the
    command line, stored with the checkpoints after those of the run's earlier sessions (a model card's)."""
    with run_folder_lock(Path(out)):
        return _pretrain(dataset, recipe, Path(out), resume, root, show_progress, command)


def _pretrain(
    dataset: str | Path, recipe: Recipe, out: Path, resume: bool, root: Path, show_progress: bool, command: str | None
) -> PretrainResult:
    get_method(recipe.method)  # unknown method: one line before any work
    train = recipe.train
    if train.steps < 1 or train.batch_size < 1 or train.seq_len < 2:
        raise UserError("train.steps and train.batch_size must be >= 1 and train.seq_len >= 2")
    if not 0 <= train.encoder_warmup < train.steps:
        raise UserError(
            f"train.encoder_warmup is {train.encoder_warmup}; it counts within train.steps ({train.steps}): "
            "use 0 (off) or fewer updates than that"
        )
    out = Path(out)
    previous = resume_point(out, resume)
    checkpoint = load_checkpoint(previous) if previous is not None else None
    if checkpoint is not None and checkpoint.agent_description["method"] != recipe.method:
        raise UserError(
            f"cannot resume {out}: its checkpoint is a {checkpoint.agent_description['method']} model, "
            f"not {recipe.method}; pass --method {checkpoint.agent_description['method']} or another --out"
        )
    device = resolve_device(train.device)
    dist = init_distributed(device)

    path = open_dataset(dataset, root)
    views = list(train.views) or None
    if checkpoint is not None:
        views = checkpoint.state["dataset"]["views"]
    cache = EpisodeCache.load_or_build(
        path,
        views=views,
        image_size=dataset_image_size(path, views)
        if checkpoint is None
        else checkpoint.agent_description["image_size"],
        progress=show_progress and dist.main,
        min_views=min_views(recipe.method),
    )
    train_episodes, held_out = split_episodes(cache.num_episodes, train.holdout_fraction, seed=train.seed)

    agent_config = dataclasses.replace(recipe.agent, device=str(device))
    agent = build_agent(recipe.method, len(cache.views), cache.action_dim, cache.image_size, agent_config)
    if checkpoint is not None:
        check_same_model(agent, checkpoint, f"resume {out}")
    if train.encoder_warmup > 0:
        agent.world_model.check_encoder_warmup()
    learner = Learner(agent)
    learner.gradient_sync = dist.average_gradients
    step = 0
    if checkpoint is not None:
        restore_learner(learner, checkpoint)
        step = checkpoint.step
    else:
        torch.manual_seed(train.seed)
    dist.broadcast_parameters(agent)

    # A resumed run draws new batches (seed depends on the step), reproducibly.
    sampler = SequenceSampler(
        cache,
        train.batch_size,
        train.seq_len,
        seed=train.seed + 1000 * dist.rank + step,
        device=device,
        prefetch=train.prefetch,
        episodes=train_episodes,
    )
    eval_sampler = SequenceSampler(
        cache,
        min(train.batch_size, 8),
        train.seq_len,
        seed=train.seed + 7,
        device=device,
        prefetch=0,
        episodes=held_out or train_episodes,
    )
    extra = {
        "recipe": recipe.to_dict(),
        "kind": "pretrain",
        "dataset": {
            "path": str(path),
            "views": list(cache.views),
            "image_size": cache.image_size,
            "fps": cache.fps,  # with the task's sim_dt, the action repeat to act with
            "action_dim": cache.action_dim,
            "episodes": cache.num_episodes,
            "frames": cache.num_frames,
            "held_out": list(held_out),
        },
        "commands": (checkpoint.state.get("commands", []) if checkpoint is not None else [])
        + [command] * bool(command),
    }
    # The linear state probe in the held-out metrics (None: no state in the dataset, nothing held out, or off).
    probe = PretrainProbe.create(cache, path, train_episodes, held_out, train.probe_episodes) if dist.main else None
    log = MetricsLog(out, enabled=dist.main)
    pictures: list[Path] = []
    last = previous if checkpoint is not None else None
    interrupted = False
    if dist.main:
        console.print(
            f"pretrain {recipe.method} on {path} ({cache.num_episodes} episodes, views "
            f"{','.join(cache.views)}; {len(held_out)} held out) -> {out}, device {device}"
            + (f", {dist.world} processes" if dist.world > 1 else "")
            + precision_note(agent)
        )
    try:
        with StepProgress(
            f"pretrain {recipe.method}", total=train.steps, start=step, enabled=show_progress and dist.main
        ) as bar:
            started = saved_at = time.perf_counter()
            out_of_time = False
            final = step >= train.steps  # a resumed run that already finished trains no more
            while not final:
                metrics = _update(learner, sampler.sample(), train.train_behavior, step < train.encoder_warmup)
                step += 1
                check_finite(metrics, step, last)
                bar.update(step, progress_info(metrics))
                out_of_time = train.max_minutes > 0 and time.perf_counter() - started > 60 * train.max_minutes
                if dist.world > 1:  # every rank stops at the same step
                    out_of_time = dist.any(out_of_time)
                final = step >= train.steps or out_of_time
                if dist.main and (step % train.log_every == 0 or final):
                    log.write(step, metrics)
                if dist.main and (step % train.eval_every == 0 or final):
                    batch = eval_sampler.sample()
                    values = held_out_metrics(agent, batch)
                    if probe is not None:
                        values.update(probe.metrics(agent))
                    log.write(step, values, prefix="eval")
                    picture = reconstruction_figure(
                        agent, batch, out / "pictures" / f"step-{step:09d}.png", list(cache.views)
                    )
                    pictures.append(picture)
                if dist.main and (
                    step % train.checkpoint_every == 0 or final or checkpoint_due(train.checkpoint_minutes, saved_at)
                ):
                    last = save_checkpoint(out, step, learner, extra, keep=train.keep_checkpoints)
                    saved_at = time.perf_counter()
            if out_of_time and dist.main:
                console.print(f"pretrain: time limit of {train.max_minutes:g} min reached at step {step}")
        if dist.world > 1:  # prove the ranks applied the same updates
            checksums = dist.parameter_checksums(agent)
            if dist.main:
                log.write(step, {"world_size": dist.world}, prefix="dist", extra={"param_checksums": checksums})
    except KeyboardInterrupt:
        interrupted = True
        if dist.main and step > 0:
            last = save_checkpoint(out, step, learner, extra, keep=train.keep_checkpoints)
    finally:
        sampler.close()
        eval_sampler.close()
        log.close()
    return PretrainResult(
        run_dir=out, step=step, checkpoint=last, metrics=log.path, pictures=pictures, interrupted=interrupted
    )
