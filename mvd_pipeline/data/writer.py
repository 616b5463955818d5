"""Crash-safe appending of whole episodes to a LeRobot v3 dataset, through lerobot's own API.

Why this exists: lerobot buffers episode metadata and writes parquet footers only in `finalize()`,
so a writer killed before `finalize()` leaves a dataset that does not load at all. We therefore
write in *sessions* (`LeRobotDataset.create`/`resume` -> `add_frame`/`save_episode` -> `finalize`)
and make each session a transaction:

* A finished episode first lands in a **spool** beside the dataset (`.NAME.mvd-spool/ep-*.npz`,
  written to a temp name then renamed). From then on it cannot be lost: a run killed with -9 loses
  at most the episode still being played.
* A session starts by snapshotting the few metadata files lerobot rewrites in place (info.json,
  stats.json, tasks.parquet) and the list of files present (`.NAME.mvd-txn/`). `resume()` writes
  new data, video and episode-metadata files and never edits old ones, so rolling back an
  interrupted session means deleting the files that are not in the list and restoring the snapshot.
* After `finalize()` the snapshot is dropped (the commit) and the spooled episodes it wrote are
  deleted. The next writer to open the dataset rolls back a half-written session and replays the
  spool, so nothing is lost and nothing half-written is ever read.
* A brand-new dataset is built in `.NAME.mvd-new/` and renamed into place after its first commit.
* One writer at a time, enforced by an `flock` on `.NAME.mvd-lock`.

`DatasetWriter` (in-process) does the transactions; `BackgroundDatasetWriter` runs it in a child
process so that video encoding overlaps with simulation on another core.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import signal
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvd_pipeline.data.episodes import EpisodeRecord
from mvd_pipeline.data.features import ACTION, DONE, REWARD, STATE, TRUNCATED, image_key, schema_mismatch, views_of
from mvd_pipeline.data.metadata import check_metadata, is_lerobot_dataset, read_info, sidecar, spool_dir
from mvd_pipeline.errors import UserError
from mvd_pipeline.locks import hold_exclusive
from mvd_pipeline.signals import die_with_parent, leave_cores_to_parent, leave_stops_to_parent, receive_from_helper

# Files lerobot's writer rewrites in place; everything else it writes is a new file.
_MUTABLE_META = ("meta/info.json", "meta/stats.json", "meta/tasks.parquet")
# Episodes per session before a commit while the spool keeps filling (bounds replay work and
# the number of small files: each session starts new data/video files).
DEFAULT_COMMIT_EVERY = 25
# One video-encoder thread (the writer runs beside the learner: signals.leave_cores_to_parent), and frames
# encoded as they are added rather than staged as PNG files and encoded at the episode's end.
ENCODING = dict(encoder_threads=1, streaming_encoding=True)


@dataclass(frozen=True)
class DatasetSpec:
    """What a writer needs to create a dataset or check that an existing one matches."""

    path: Path  # ROOT/USER/NAME
    repo_id: str
    features: dict
    fps: int
    task: str  # the natural-language task string stored with every frame
    robot_type: str | None = None
    use_videos: bool = True


def _rmtree(path: Path) -> None:
    """Remove a folder so that a kill half-way never leaves it looking complete."""
    if path.exists():
        doomed = path.with_name(path.name + f".deleting-{os.getpid()}")
        os.replace(path, doomed)
        shutil.rmtree(doomed)


def _files_under(path: Path) -> list[str]:
    return sorted(str(p.relative_to(path)) for p in path.rglob("*") if p.is_file())


# ---------------------------------------------------------------------------------------------
# Spool: durable hand-off of finished episodes (npz, loaded with allow_pickle=False).


def save_spooled_episode(directory: Path, seq: int, episode: EpisodeRecord) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    final = directory / f"ep-{seq:09d}.npz"
    tmp = directory / f".ep-{seq:09d}.npz.tmp"
    arrays = {f"image.{v}": frames for v, frames in episode.images.items()}
    with open(tmp, "wb") as f:
        np.savez(
            f,
            state=episode.state,
            action=episode.action,
            reward=episode.reward,
            done=episode.done,
            truncated=episode.truncated,
            seed=np.int64(episode.seed),
            **arrays,
        )
    os.replace(tmp, final)
    return final


def load_spooled_episode(file: Path) -> EpisodeRecord:
    with np.load(file, allow_pickle=False) as z:
        images = {k[len("image.") :]: z[k] for k in z.files if k.startswith("image.")}
        return EpisodeRecord(
            images=images,
            state=z["state"],
            action=z["action"],
            reward=z["reward"],
            done=z["done"],
            truncated=z["truncated"],
            seed=int(z["seed"]),
        )


def spooled_files(directory: Path) -> list[Path]:
    return sorted(directory.glob("ep-*.npz")) if directory.is_dir() else []


# ---------------------------------------------------------------------------------------------


class DatasetWriter:
    """Owns one dataset for writing: lock, recovery, schema check, transactional sessions."""

    def __init__(self, spec: DatasetSpec, commit_every: int = DEFAULT_COMMIT_EVERY):
        self.spec = spec
        self.path = spec.path
        self.commit_every = commit_every
        self._lock_file = None
        self._dataset = None  # the open lerobot session, if any
        self._session_files: list[Path] = []  # spool files written by the open session
        self._check_writable()
        self._lock()
        try:
            half_written = (sidecar(self.path, "txn") / "files.json").is_file()
            if not half_written:
                self._check_existing()  # before recovery: refusing touches nothing
            self.recover()
            if half_written:
                self._check_existing()  # recovery restored the metadata lerobot rewrites in place
        except BaseException:
            self.close()
            raise

    # -- setup -------------------------------------------------------------------------------

    def _check_writable(self) -> None:
        parent = self.path.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise UserError(f"cannot create dataset folder {parent}: {e.strerror}; choose a writable --root") from e
        if not os.access(parent, os.W_OK | os.X_OK):
            raise UserError(f"dataset folder {parent} is not writable; choose a writable --root")

    def _lock(self) -> None:
        self._lock_file = hold_exclusive(
            sidecar(self.path, "lock"), f"another mvd process is writing {self.path}", "wait for it to finish"
        )

    def _check_existing(self) -> None:
        if self.path.exists() and not is_lerobot_dataset(self.path):
            raise UserError(
                f"{self.path} exists but is not a LeRobot dataset (no meta/info.json); "
                "choose another --repo-id or --root"
            )
        if is_lerobot_dataset(self.path):
            check_metadata(self.path)
            info = read_info(self.path)
            problem = schema_mismatch(info["features"], self.spec.features, info["fps"], self.spec.fps)
            if problem:
                raise UserError(
                    f"cannot append to {self.path}: {problem}; use another --repo-id for "
                    "this task/size/storage, or remove the old dataset"
                )

    def recover(self) -> None:
        """Undo a half-written session and drop a half-built new dataset (we hold the lock)."""
        old = sidecar(self.path, "old")  # a merge swaps datasets: path -> old, new -> path
        if old.exists() and not self.path.exists():
            os.replace(old, self.path)
        _rmtree(old)
        _rmtree(sidecar(self.path, "new"))
        for stale in self.path.parent.glob(f"{self.path.name}*.deleting-*"):
            shutil.rmtree(stale, ignore_errors=True)
        txn = sidecar(self.path, "txn")
        if (txn / "files.json").is_file():
            committed = set(json.loads((txn / "files.json").read_text()))
            for rel in _files_under(self.path):
                if rel not in committed:
                    (self.path / rel).unlink()
            for rel in _MUTABLE_META:
                saved = txn / rel.replace("/", "__")
                if saved.is_file():
                    tmp = self.path / (rel + ".restore")
                    shutil.copyfile(saved, tmp)
                    os.replace(tmp, self.path / rel)
            shutil.rmtree(self.path / "images", ignore_errors=True)  # lerobot's PNG staging
            for d in sorted(self.path.rglob("*"), reverse=True):
                if d.is_dir() and not any(d.iterdir()):
                    d.rmdir()
        _rmtree(txn)

    # -- state -------------------------------------------------------------------------------

    @property
    def committed_episodes(self) -> int:
        return int(read_info(self.path)["total_episodes"]) if is_lerobot_dataset(self.path) else 0

    # -- sessions ----------------------------------------------------------------------------

    def _begin(self) -> None:
        # lazy: lerobot.datasets.lerobot_dataset costs ~5 s beyond torch (measured); only the writer's
        # session needs it, and this module is imported by every stage
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        if is_lerobot_dataset(self.path):
            txn = sidecar(self.path, "txn")
            staging = txn.with_name(txn.name + ".tmp")
            _rmtree(staging)
            staging.mkdir()
            for rel in _MUTABLE_META:
                if (self.path / rel).is_file():
                    shutil.copyfile(self.path / rel, staging / rel.replace("/", "__"))
            (staging / "files.json").write_text(json.dumps(_files_under(self.path)))
            os.replace(staging, txn)  # from here on, a crash rolls this session back
            self._dataset = LeRobotDataset.resume(self.spec.repo_id, root=self.path, **ENCODING)
        else:
            self._dataset = LeRobotDataset.create(
                self.spec.repo_id,
                fps=self.spec.fps,
                features=self.spec.features,
                root=sidecar(self.path, "new"),
                robot_type=self.spec.robot_type,
                use_videos=self.spec.use_videos,
                **ENCODING,
            )

    def _commit(self) -> None:
        self._dataset.finalize()
        self._dataset = None
        new = sidecar(self.path, "new")
        if new.exists():
            os.replace(new, self.path)  # publish a complete first version
        _rmtree(sidecar(self.path, "txn"))
        staging = self.path / "images"  # lerobot's per-frame PNG staging, empty once encoded
        if staging.is_dir() and not any(p.is_file() for p in staging.rglob("*")):
            shutil.rmtree(staging)
        for f in self._session_files:
            f.unlink(missing_ok=True)
        self._session_files = []

    def write(self, episode: EpisodeRecord, spool_file: Path | None = None) -> None:
        """Add one episode to the open session (opening one if needed); commit every N."""
        if self._dataset is None:
            self._begin()
        views = views_of(self.spec.features)
        missing = [v for v in views if v not in episode.images]
        if missing:
            raise ValueError(f"episode lacks views {missing}")
        ds = self._dataset
        for t in range(len(episode)):
            frame = {image_key(v): episode.images[v][t] for v in views}
            frame[STATE] = episode.state[t]
            frame[ACTION] = episode.action[t]
            frame[REWARD] = episode.reward[t : t + 1]
            frame[DONE] = episode.done[t : t + 1]
            frame[TRUNCATED] = episode.truncated[t : t + 1]
            frame["task"] = self.spec.task
            ds.add_frame(frame)
        ds.save_episode(parallel_encoding=False)  # one process per camera costs more than it saves at 64x64
        if spool_file is not None:
            self._session_files.append(spool_file)
        if len(self._session_files) >= self.commit_every:
            self._commit()

    def commit(self) -> None:
        if self._dataset is not None:
            self._commit()

    def replay_spool(self, on_episode=None) -> int:
        """Write every spooled episode (finished before an interruption) into the dataset."""
        files = spooled_files(spool_dir(self.path))
        for f in files:
            self.write(load_spooled_episode(f), spool_file=f)
            if on_episode:
                on_episode()
        self.commit()
        return len(files)

    def close(self) -> None:
        """Release the lock. An uncommitted session stays on disk to be rolled back next time."""
        spool = spool_dir(self.path)
        if self._lock_file is not None and spool.is_dir() and not any(spool.iterdir()):
            spool.rmdir()
        if self._lock_file is not None:
            self._lock_file.close()
            self._lock_file = None


# ---------------------------------------------------------------------------------------------
# Background writer: the same transactions in a child process.


def _quiet_encoders() -> None:
    """SVT-AV1, FFmpeg and datasets print banners for every episode (FFmpeg's muxer straight to
    file descriptor 2, whatever PyAV's log level). The writer reports its failures through its
    queue, so its own stderr goes to /dev/null and the user's terminal keeps only the progress bar."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)
    os.close(devnull)
    os.environ.setdefault("SVT_LOG", "1")
    os.environ.setdefault("HF_DATASETS_DISABLE_PROGRESS_BARS", "1")  # per-episode "Map" bars
    # lerobot re-enables the bars after each episode; with the variable set, datasets warns instead.
    warnings.filterwarnings("ignore", message="Cannot enable progress bars")
    try:  # lazy: optional here, and only the writer's own child process needs it
        import av.logging

        av.logging.set_level(av.logging.ERROR)
    except ImportError:
        pass


def _writer_main(spec: DatasetSpec, commit_every: int, inbox, outbox) -> None:
    die_with_parent(signal.SIGKILL)  # no orphan keeps writing
    leave_cores_to_parent()  # video encoding waits for the cores the learner leaves idle
    _quiet_encoders()
    leave_stops_to_parent()  # Ctrl-C and SIGTERM are the parent's to handle: it drains us
    try:
        writer = DatasetWriter(spec, commit_every=commit_every)
    except UserError as e:
        outbox.put(("error", str(e)))
        return
    except Exception as e:  # noqa: BLE001 - reported to the parent as one line (our stderr is /dev/null)
        outbox.put(("error", f"dataset writer failed to open {spec.path}: {type(e).__name__}: {e}"))
        return
    try:
        pending = spooled_files(spool_dir(spec.path))
        next_seq = int(pending[-1].stem.split("-")[1]) + 1 if pending else 0
        outbox.put(("ready", writer.committed_episodes, len(pending), next_seq))
        writer.replay_spool(on_episode=lambda: outbox.put(("saved", 1)))
        while True:
            message = inbox.get()
            if message[0] == "close":
                break
            file = Path(message[1])
            writer.write(load_spooled_episode(file), spool_file=file)
            outbox.put(("saved", 1))
        writer.commit()
        outbox.put(("closed", writer.committed_episodes))
    except Exception as e:  # report, then let the parent raise
        outbox.put(("error", f"dataset writer failed: {type(e).__name__}: {e}"))
    finally:
        writer.close()


class BackgroundDatasetWriter:
    """Spools finished episodes durably and writes them to the dataset in a child process.

    Usage: `with BackgroundDatasetWriter(spec) as w: w.submit(episode)`. `w.next_episode_index`
    is the index the next submitted episode will get (existing + spooled ones count).
    """

    def __init__(self, spec: DatasetSpec, commit_every: int = DEFAULT_COMMIT_EVERY):
        self.spec = spec
        ctx = mp.get_context("spawn")  # no fork of a process that holds GL contexts
        self._inbox = ctx.Queue()
        self._outbox = ctx.Queue()
        self._process = ctx.Process(
            target=_writer_main,
            args=(spec, commit_every, self._inbox, self._outbox),
            daemon=True,
            name="mvd-dataset-writer",
        )
        self._process.start()
        self.saved = 0  # episodes written into the dataset by this writer (replayed ones included)
        self.final_total: int | None = None
        kind, *rest = self._receive()
        if kind != "ready":
            raise RuntimeError(f"unexpected writer message {kind}")
        self.existing_episodes, self.replayed_episodes, self._next_seq = rest
        self.next_episode_index = self.existing_episodes + self.replayed_episodes
        self._spool = spool_dir(spec.path)

    def _receive(self, timeout: float | None = None):
        died = "the dataset writer process died; rerun to recover the dataset"
        return receive_from_helper(self._process, self._outbox, died, UserError, timeout)

    def poll(self) -> int:
        """Count acknowledgements that have arrived; returns episodes saved so far."""
        while True:
            try:
                message = self._outbox.get_nowait()
            except Exception:
                return self.saved
            if message[0] == "error":
                raise UserError(message[1])
            if message[0] == "saved":
                self.saved += 1

    def submit(self, episode: EpisodeRecord) -> int:
        """Make the episode durable (spool) and queue it for writing; returns its episode index."""
        file = save_spooled_episode(self._spool, self._next_seq, episode)
        self._next_seq += 1
        self._inbox.put(("episode", str(file)))
        index = self.next_episode_index
        self.next_episode_index += 1
        self.poll()
        return index

    def close(self) -> int:
        """Write everything queued, commit, stop the child; returns the dataset's episode count."""
        if self.final_total is None:
            self._inbox.put(("close",))
            while True:
                message = self._receive()
                if message[0] == "saved":
                    self.saved += 1
                elif message[0] == "closed":
                    self.final_total = message[1]
                    break
            self._process.join()
        return self.final_total

    def __enter__(self) -> BackgroundDatasetWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
