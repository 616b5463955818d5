"""`mvd collect`: simulator episodes -> a LeRobot v3 dataset, crash-safe, in one or more processes.

Episode i of a dataset is played with seed `seed + i`, so a dataset is a pure function of the
command line whatever the number of workers: with W workers, worker k plays a contiguous block of
episode indices into its own shard dataset, and the shards are merged in order with lerobot's
`aggregate_datasets`.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import signal
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from functools import partial
from pathlib import Path
from queue import Empty
from types import SimpleNamespace

from mvd_pipeline import __version__
from mvd_pipeline.data.episodes import EpisodeRecord
from mvd_pipeline.data.hub import append_provenance
from mvd_pipeline.data.location import dataset_path
from mvd_pipeline.data.metadata import check_metadata, is_lerobot_dataset, read_info, sidecar
from mvd_pipeline.data.writer import BackgroundDatasetWriter, DatasetSpec, DatasetWriter
from mvd_pipeline.envs import get_task_spec, make_env, resolve_views
from mvd_pipeline.errors import UserError
from mvd_pipeline.image_size import IMAGE_SIZE
from mvd_pipeline.progress import EpisodeProgress
from mvd_pipeline.signals import die_with_parent, stop_on_sigterm
from mvd_pipeline.stages.common import dataset_spec_for_env
from mvd_pipeline.stages.policies import check_policy, make_policy
from mvd_pipeline.stages.rollout import play_episode


@dataclass
class CollectConfig:
    task: str
    episodes: int
    repo_id: str
    root: Path = Path("datasets")
    policy: str = "random"  # random, expert, or a run/checkpoint folder
    noise: float = 0.0  # Gaussian action noise (std) on the expert's or trained actor's actions
    random_segments: float = 0.0  # expert only: share of segments played as one held random action
    workers: int = 1
    seed: int = 0
    video: bool = True
    episode_steps: int | None = None
    size: int = IMAGE_SIZE
    action_repeat: int | None = None
    views: list[str] | None = None
    command: str = ""  # the command line that asked for it, for the dataset's provenance log


@dataclass
class CollectResult:
    path: Path
    episodes_added: int
    total_episodes: int
    frames: int
    seconds: float
    returns: list[float] = field(default_factory=list)
    interrupted: bool = False
    startup_seconds: float = 0.0  # until the simulator(s) and the dataset writer were ready

    @property
    def steady_frames_per_second(self) -> float:
        """Throughput once running: what a long collection converges to."""
        busy = self.seconds - self.startup_seconds
        return self.frames / busy if busy > 0 else 0.0

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    @property
    def mean_return(self) -> float:
        return sum(self.returns) / len(self.returns) if self.returns else float("nan")


def _validate(cfg: CollectConfig) -> Path:
    get_task_spec(cfg.task)
    if not isinstance(cfg.episodes, int) or cfg.episodes < 1:
        raise UserError(f"--episodes must be a positive number of episodes to add, not {cfg.episodes}")
    if not isinstance(cfg.workers, int) or cfg.workers < 1:
        raise UserError(f"--workers must be at least 1, not {cfg.workers}")
    views = resolve_views(get_task_spec(cfg.task), cfg.views)
    check_policy(cfg.policy, cfg.task, views, cfg.size, cfg.noise, cfg.random_segments)
    path = dataset_path(cfg.root, cfg.repo_id)
    if is_lerobot_dataset(path):
        check_metadata(path)  # before any simulator starts: a damaged dataset is one line, nothing changed
    return path


def _make_env(cfg: CollectConfig):
    return make_env(
        cfg.task,
        size=cfg.size,
        action_repeat=cfg.action_repeat,
        seed=cfg.seed,
        views=cfg.views,
        episode_steps=cfg.episode_steps,
    )


def _play_into(
    cfg: CollectConfig, path: Path, repo_id: str, episodes: int, first_index: int | None, report, on_ready=lambda: None
) -> tuple[int, bool]:
    """Play `episodes` episodes into the dataset at `path`. Returns (dataset total, interrupted).

    first_index: the episode index (hence seed) of the first episode; None continues the dataset.
    report(episode) is called for every finished episode.
    """
    env = _make_env(cfg)
    try:
        policy = make_policy(cfg.policy, env, noise=cfg.noise, random_segments=cfg.random_segments)
        spec = dataset_spec_for_env(cfg.task, env, path, repo_id, cfg.video)
        with BackgroundDatasetWriter(spec) as writer:
            index = writer.next_episode_index if first_index is None else first_index
            on_ready()
            try:
                for i in range(episodes):
                    episode = play_episode(env, policy, seed=cfg.seed + index + i)
                    writer.submit(episode)
                    report(episode)
            except KeyboardInterrupt:
                # The episode in progress is dropped; finished ones are spooled and get written.
                return writer.close(), True
        return writer.final_total, False
    finally:
        env.close()


def collect(cfg: CollectConfig, show_progress: bool = True) -> CollectResult:
    """Record `cfg.episodes` new episodes of `cfg.task` into `ROOT/USER/NAME` (appending)."""
    path = _validate(cfg)
    start = time.perf_counter()
    returns: list[float] = []
    frames = 0
    ready_at = start
    with EpisodeProgress(f"collect {cfg.task}", total=cfg.episodes, enabled=show_progress) as bar:

        def on_ready() -> None:
            nonlocal ready_at
            ready_at = time.perf_counter()
            bar.start()

        def report(episode: EpisodeRecord) -> None:
            nonlocal frames
            returns.append(episode.episode_return)
            frames += len(episode)
            bar.update(len(returns), frames, returns)

        if cfg.workers == 1:
            total, interrupted = _play_into(cfg, path, cfg.repo_id, cfg.episodes, None, report, on_ready)
        else:
            total, interrupted = _collect_parallel(cfg, path, report, on_ready, quiet=not show_progress)
    if returns:  # meta/mvd_provenance.json: how each part of the dataset was made (the dataset card shows it)
        from mvd_pipeline.envs.rendering import offscreen_samples  # here: MuJoCo, loaded by the episodes by now

        append_provenance(
            path,
            {
                "command": cfg.command,
                "task": cfg.task,
                "policy": cfg.policy,
                "noise": cfg.noise,
                "random_segments": cfg.random_segments,
                "seed": cfg.seed,
                "render_samples": offscreen_samples(),  # $MVD_RENDER_SAMPLES is not on the command line
                "episodes_added": len(returns),
                "version": __version__,
                "date": datetime.now(UTC).isoformat(timespec="seconds"),
            },
        )
    return CollectResult(
        path=path,
        episodes_added=len(returns),
        total_episodes=total,
        frames=frames,
        seconds=time.perf_counter() - start,
        returns=returns,
        interrupted=interrupted,
        startup_seconds=ready_at - start,
    )


# ---------------------------------------------------------------------------------------------
# Several workers: shard datasets merged with lerobot's aggregate_datasets.


def _shard_main(cfg: CollectConfig, path: Path, repo_id: str, episodes: int, first_index: int, queue) -> None:
    # The parent decides about Ctrl-C; it stops us with SIGTERM (terminate), which, like a SIGTERM sent
    # to the whole group, drops the episode in progress and writes the finished ones to our shard.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    stop_on_sigterm()
    die_with_parent(signal.SIGTERM)  # a parent killed with -9 leaves no worker playing on

    def report(episode: EpisodeRecord) -> None:
        queue.put(("episode", len(episode), episode.episode_return))

    try:
        _play_into(cfg, path, repo_id, episodes, first_index, report)
        queue.put(("done", str(path)))
    except KeyboardInterrupt:
        pass  # stopped while closing: the spool keeps the finished episodes, the parent settles the shard
    except UserError as e:
        queue.put(("error", str(e)))
    except Exception as e:  # noqa: BLE001 - reported to the parent as one line
        queue.put(("error", f"worker failed: {type(e).__name__}: {e}"))


@contextmanager
def _lerobot_quiet(quiet: bool):
    """lerobot's merge draws its own tqdm bars and lets libav print its muxer notes to stderr; under
    --quiet neither should show. Both are restored afterwards."""
    if not quiet:
        yield
        return
    # lazy: lerobot.datasets.aggregate costs ~3.5 s beyond torch (measured); only a merge of shards needs it
    import av.logging
    import lerobot.datasets.aggregate as aggregate

    bars = aggregate.tqdm
    aggregate.tqdm = SimpleNamespace(tqdm=partial(bars.tqdm, disable=True))
    av.logging.set_libav_level(av.logging.ERROR)
    try:
        yield
    finally:
        aggregate.tqdm = bars
        av.logging.set_libav_level(av.logging.WARNING)


def _merge_shards(target: Path, repo_id: str, shards: list[Path], quiet: bool = False) -> None:
    """target := target + shards (in order), swapped in atomically (the lock is held)."""
    from lerobot.datasets.aggregate import aggregate_datasets  # lazy: as _lerobot_quiet's

    sources = ([target] if is_lerobot_dataset(target) else []) + [s for s in shards if is_lerobot_dataset(s)]
    if not sources or sources == [target]:
        return
    if is_lerobot_dataset(target):
        _index_episode_metadata_by_location(target)  # one merged by an earlier version of this code
    merged = sidecar(target, "new")
    with _lerobot_quiet(quiet):
        aggregate_datasets(
            repo_ids=[f"{repo_id}-part{i}" for i in range(len(sources))],
            aggr_repo_id=repo_id,
            roots=sources,
            aggr_root=merged,
        )
    _index_episode_metadata_by_location(merged)
    old = sidecar(target, "old")
    if target.exists():
        os.replace(target, old)  # recovery puts it back if we die before the next line
    os.replace(merged, target)
    if old.exists():
        shutil.rmtree(old)


_EPISODE_META_INDEX = ("meta/episodes/chunk_index", "meta/episodes/file_index")


def _index_episode_metadata_by_location(root: Path) -> None:
    """Make each row of meta/episodes name the file it lies in. lerobot 0.6.1's aggregate_datasets writes
    other indices there (the fault lerobot PR #2861 describes), and the next merge, which reads the episode
    files by those indices, then fails on a file that does not exist. Each file is replaced atomically,
    through a temp file outside the dataset (lerobot reads every parquet file under meta/episodes)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    for path in sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
        location = (int(path.parent.name.removeprefix("chunk-")), int(path.stem.removeprefix("file-")))
        table = pq.read_table(path)
        if all(set(table.column(name).to_pylist()) == {value} for name, value in zip(_EPISODE_META_INDEX, location)):
            continue
        for name, value in zip(_EPISODE_META_INDEX, location):
            column = table.schema.get_field_index(name)
            table = table.set_column(column, name, pa.array([value] * len(table), table.schema.field(name).type))
        tmp = sidecar(root, "meta-index")
        pq.write_table(table, tmp)
        os.replace(tmp, path)


def _collect_parallel(cfg: CollectConfig, path: Path, report, on_ready, quiet: bool) -> tuple[int, bool]:
    probe = _make_env(cfg)  # to learn the state size for the schema check
    spec = dataset_spec_for_env(cfg.task, probe, path, cfg.repo_id, cfg.video)
    probe.close()
    owner = DatasetWriter(spec)  # lock + schema check + recovery of the target for the whole run
    try:
        owner.replay_spool()
        shard_root = sidecar(path, "shards")
        plan_file = shard_root / "plan.json"
        base = owner.committed_episodes
        if plan_file.is_file():  # an interrupted run: keep what its workers finished
            plan = json.loads(plan_file.read_text())
            shard_paths = [Path(p) for p in plan["shards"]]
            for shard in shard_paths:
                if shard.parent.exists():
                    _settle(replace(spec, path=shard))
            _merge_shards(path, cfg.repo_id, shard_paths, quiet)
            base = max(read_info(path)["total_episodes"], plan["end"])  # never reuse a planned seed
            shutil.rmtree(shard_root)
        counts = [cfg.episodes // cfg.workers + (k < cfg.episodes % cfg.workers) for k in range(cfg.workers)]
        starts = [base + sum(counts[:k]) for k in range(cfg.workers)]
        shard_paths = [shard_root / f"shard-{k}" / "data" for k in range(cfg.workers)]
        shard_root.mkdir(parents=True, exist_ok=True)
        plan_file.write_text(json.dumps({"shards": [str(p) for p in shard_paths], "end": base + cfg.episodes}))
        ctx = mp.get_context("spawn")
        queue = ctx.Queue()
        procs = [
            ctx.Process(
                target=_shard_main,
                name=f"mvd-collect-{k}",
                args=(cfg, shard_paths[k], f"{cfg.repo_id}-shard{k}", counts[k], starts[k], queue),
            )
            for k in range(cfg.workers)
            if counts[k] > 0
        ]
        for p in procs:
            p.start()
        on_ready()
        done, interrupted, error = 0, False, None
        try:
            while done < len(procs):
                ended = [p.exitcode for p in procs if p.exitcode is not None]  # before the read: see below
                try:
                    # Once a worker has ended, read what is queued without waiting: the others' episodes
                    # would keep a wait from ever timing out, and the check below from ever running.
                    kind, *rest = queue.get_nowait() if len(ended) > done else queue.get(timeout=1.0)
                except Empty:
                    # A worker's last message is in the queue before it ends, so one that ended before this
                    # read without saying "done" was killed (kill -9, out of memory): waiting on is forever.
                    if len(ended) > done:
                        code = next((c for c in ended if c), 0)
                        error = (
                            f"a collect worker ended without finishing (exit code {code}); run the command "
                            "again: it keeps the episodes the workers finished, then plays --episodes more"
                        )
                        break
                    continue
                if kind == "episode":
                    report(_Finished(*rest))
                elif kind == "done":
                    done += 1
                else:
                    error = rest[0]
                    break
        except KeyboardInterrupt:
            interrupted = True
        if error or interrupted:
            for p in procs:
                p.terminate()  # their finished episodes are spooled; a re-run merges them
        for p in procs:
            p.join()
        if error:
            raise UserError(error)
        if interrupted:
            for shard in shard_paths:
                if shard.parent.exists():
                    _settle(replace(spec, path=shard))
        _merge_shards(path, cfg.repo_id, shard_paths, quiet)
        shutil.rmtree(shard_root)
        return read_info(path)["total_episodes"], interrupted
    finally:
        owner.close()


@dataclass
class _Finished:
    """What a worker reports about a finished episode (enough for the progress bar)."""

    frames: int
    episode_return: float

    def __len__(self) -> int:
        return self.frames


def _settle(spec: DatasetSpec) -> None:
    """Roll back a half-written session of a dataset and write its spooled episodes."""
    writer = DatasetWriter(spec)
    try:
        writer.replay_spool()
    finally:
        writer.close()
