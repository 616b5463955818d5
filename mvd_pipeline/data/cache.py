"""The episode cache: every episode of a LeRobot dataset decoded once into memory-mappable uint8 files.

Training samples thousands of random windows per second; decoding AV1 video (or PNG images) for each
of them is what makes a plain `DataLoader` over `LeRobotDataset` slow. So each episode is decoded
*once*, through lerobot's own reading path (`lerobot.datasets.video_utils.decode_video_frames` over all
the timestamps of an episode at once for videos, the `datasets.Image` feature for images stored in
parquet, the parquet data files for actions and rewards), into flat files beside the dataset. The
sequence sampler (`mvd_pipeline.data.sampler`) reads windows straight out of these files.

Layout (`.NAME.mvd-cache/` beside `ROOT/USER/NAME`, one sub-folder per choice of views and size)::

    .NAME.mvd-cache/
      lock                          flock: one builder/appender at a time (readers need none)
      v2-64px-<key>/                key = hash of the cache format, fps, the chosen views, their
                                    features and the image size
        manifest.json               the commit record: episodes (length, fingerprint, source), views,
                                    sizes; N = num_frames. Written last, atomically (temp + rename).
        images.u8                   (N, V, 3, H, W) uint8, C order: frame-major, so a window of T
                                    frames is one contiguous read that is already (T, V, 3, H, W)
        action.f32                  (N, A) float32: row t's action (the one taken at t, unshifted)
        reward.f32                  (N,) float32: row t's `next.reward` (unshifted)
        done.u8, truncated.u8       (N,) 0/1: row t's `next.done` / `next.truncated`

Rows are stored in LeRobot's convention (row t = observation at t, action at t, reward after it);
the sampler does the shift to the RSSM's (x_t, a_{t-1}, r_t). Each file is raw little-endian data,
`np.memmap(file, dtype, mode="r", shape=(N, ...))` opens it; bytes past N (from a build that was
killed before its commit) are ignored and overwritten by the next build.

Keyed by content: every dataset episode gets a fingerprint (its row in `meta/episodes`: length,
index range, data/video file and timestamps of the chosen views, and its stats). Opening a cache
compares fingerprints: a matching prefix is kept, episodes *added* to the dataset are decoded and
appended (the old ones are not touched), anything else (an episode changed, removed or reordered, other
features or fps) rebuilds the cache in a staging folder that replaces the old one only when complete.

`EpisodeCache.append_episode(record)` adds an in-memory episode (a fresh online rollout in the finetune
stage) without decoding anything; once the same episode has been written to the dataset, the next
`load_or_build` recognises it (same length, actions and rewards) and keeps it.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from mvd_pipeline.atomic import write_text_atomic
from mvd_pipeline.data.decode import (
    CACHE_FORMAT,
    DatasetSource,
    EpisodeReader,
    config_key,
    dataset_image_size,
    episode_digest,
    read_source,
    to_square,
)
from mvd_pipeline.data.features import views_of
from mvd_pipeline.data.hub import open_dataset
from mvd_pipeline.data.metadata import sidecar
from mvd_pipeline.errors import UserError
from mvd_pipeline.image_size import IMAGE_SIZE, check_image_size

_COMMIT_FRAMES = 20_000  # a long build commits (fsync + manifest) at least this often: a kill keeps the rest
_FILES = {  # file name -> dtype
    "images.u8": np.uint8,
    "action.f32": np.float32,
    "reward.f32": np.float32,
    "done.u8": np.uint8,
    "truncated.u8": np.uint8,
}


# ------------------------------------------------------------------------------------------------
# The cache


@contextmanager
def _locked(root: Path):
    root.mkdir(parents=True, exist_ok=True)
    with open(root / "lock", "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _write_manifest(directory: Path, manifest: dict) -> None:
    write_text_atomic(directory / "manifest.json", json.dumps(manifest))


def _rmtree(path: Path) -> None:
    if path.exists():
        doomed = path.with_name(path.name + f".deleting-{os.getpid()}")
        os.replace(path, doomed)
        shutil.rmtree(doomed, ignore_errors=True)


class EpisodeCache:
    """Decoded episodes of one dataset (chosen views, one image size) in memory-mappable files.

    Make one with `EpisodeCache.load_or_build(dataset)` (alias `build`); it holds only metadata in RAM.
    `images`, `actions`, ... are read-only `np.memmap`s of what is committed. Reading a window for the
    sampler goes through `read_rows` (one `pread` into the caller's buffer, no page mapping kept).
    """

    def __init__(self, directory: Path, manifest: dict, dataset_path: Path | None = None):
        self.directory = Path(directory)
        self.dataset_path = dataset_path
        self._manifest = manifest
        self._fds: dict[str, int] = {}
        self.version = 0  # bumped when episodes are appended; the sampler re-reads the episode table
        self._refresh()

    # -- construction -----------------------------------------------------------------------------

    @classmethod
    def load_or_build(
        cls,
        dataset: str | Path,
        views: list[str] | None = None,
        image_size=IMAGE_SIZE,
        *,
        root: str | Path = "datasets",
        cache_dir: str | Path | None = None,
        progress: bool = True,
        min_views: int = 1,
    ) -> EpisodeCache:
        """The cache of `dataset` (a folder or Hub repo id), brought up to date with it.

        Decodes only what is missing: everything the first time, the added episodes after episodes
        were added, everything again (into a staging folder) when the dataset changed otherwise.
        `views`: all `observation.images.*` cameras (None) or a subset, in the order given.
        `image_size`: the model's (square) size; frames of another size are resized (cv2 INTER_AREA,
        non-square ones centre-cropped first) and one line says so.
        `cache_dir`: where to keep the cache instead of `.NAME.mvd-cache/` beside the dataset.
        `min_views`: how many cameras the method needs (a UserError listing the cameras if fewer).
        """
        size = check_image_size(image_size)
        path = open_dataset(dataset, root)
        source = read_source(path, views, size)
        if len(source.views) < min_views:
            available = views_of(source.info["features"])
            raise UserError(
                f"the method needs {min_views} cameras but {'the chosen views are' if views else path.name + ' has'} "
                f"{len(source.views)} ({', '.join(source.views)}); the dataset's cameras are "
                f"{', '.join(available)}: choose a single-view method or a dataset with more cameras"
            )
        base = Path(cache_dir) if cache_dir is not None else sidecar(path, "cache")
        try:
            existing = next(p for p in [base, *base.parents] if p.exists())
            if not os.access(existing, os.W_OK | os.X_OK):
                raise PermissionError(13, "Permission denied")
            base.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise UserError(
                f"cannot write the episode cache at {base}: {e.strerror}; pass a writable cache_dir (--cache-dir)"
            ) from e
        directory = base / f"v{len(source.views)}-{size}px-{config_key(source.config)}"
        with _locked(base):
            for stale in base.glob("*.building-*"):
                shutil.rmtree(stale, ignore_errors=True)
            for stale in base.glob("*.deleting-*"):
                shutil.rmtree(stale, ignore_errors=True)
            manifest = cls._read_manifest(directory)
            if manifest is not None and manifest.get("config") != source.config:
                manifest = None
            keep = cls._matching_prefix(manifest, source) if manifest is not None else 0
            if manifest is None or keep < cls._dataset_prefix(manifest):
                cls._build(directory, source, size, progress)
            else:
                cls._extend(directory, manifest, source, size, progress, keep)
            manifest = cls._read_manifest(directory)
        return cls(directory, manifest, dataset_path=path)

    @classmethod
    def open(cls, directory: str | Path) -> EpisodeCache:
        """An existing cache folder as it is (no check against its dataset)."""
        manifest = cls._read_manifest(Path(directory))
        if manifest is None:
            raise UserError(
                f"{directory} is not an episode cache (no manifest.json); build it with "
                "EpisodeCache.load_or_build(dataset)"
            )
        return cls(Path(directory), manifest)

    @staticmethod
    def _read_manifest(directory: Path) -> dict | None:
        try:
            manifest = json.loads((directory / "manifest.json").read_text())
        except (OSError, ValueError):
            return None
        if manifest.get("format") != CACHE_FORMAT:
            return None
        frames = int(manifest["num_frames"])
        for name in _FILES:  # a file shorter than its commit: not a cache
            need = frames * manifest["row_bytes"][name]
            if not (directory / name).is_file() or (directory / name).stat().st_size < need:
                return None
        return manifest

    @staticmethod
    def _dataset_prefix(manifest: dict) -> int:
        return sum(1 for e in manifest["episodes"] if e["source"] == "dataset")

    @staticmethod
    def _matching_prefix(manifest: dict, source: DatasetSource) -> int:
        """How many leading cached episodes are the dataset's first episodes, unchanged.

        Appended episodes (from `append_episode`) count once the dataset holds them; they are
        recognised by length and a digest of their actions and rewards (no image decoding).
        """
        keep = 0
        reader = None
        try:
            for i, entry in enumerate(manifest["episodes"]):
                if i >= len(source.episodes):
                    break
                if entry["source"] == "dataset":
                    if entry["fingerprint"] != source.fingerprints[i]:
                        break
                else:
                    if int(entry["length"]) != int(source.episodes[i]["length"]):
                        break
                    reader = reader or EpisodeReader(source, manifest["config"]["image_size"])
                    action, reward = reader.read_rows_only(i)
                    if episode_digest(action, reward) != entry["digest"]:
                        break
                keep += 1
        finally:
            if reader is not None:
                reader.close()
        return keep

    @classmethod
    def _new_manifest(cls, source: DatasetSource, size: int) -> dict:
        v, a = len(source.views), source.action_dim
        return {
            "format": CACHE_FORMAT,
            "config": source.config,
            "dataset": str(source.path),
            "views": source.views,
            "image_size": size,
            "source_shapes": {k: list(s) for k, s in source.source_shapes.items()},
            "action_dim": a,
            "layout": "images.u8 (N, V, 3, H, W) uint8; action.f32 (N, A); reward.f32 (N,); done.u8, "
            "truncated.u8 (N,); rows in LeRobot's convention (unshifted)",
            "row_bytes": {
                "images.u8": v * 3 * size * size,
                "action.f32": 4 * a,
                "reward.f32": 4,
                "done.u8": 1,
                "truncated.u8": 1,
            },
            "num_frames": 0,
            "episodes": [],
        }

    @classmethod
    def _build(cls, directory: Path, source: DatasetSource, size: int, progress: bool) -> None:
        """Decode the whole dataset into a staging folder, then swap it in (the old one stays till then)."""
        staging = directory.with_name(directory.name + f".building-{os.getpid()}")
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True)
        manifest = cls._new_manifest(source, size)
        for name in _FILES:
            (staging / name).touch()
        _write_manifest(staging, manifest)
        try:
            cls._decode_into(staging, manifest, source, size, progress, first=0)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        if directory.exists():
            _rmtree(directory)
        os.replace(staging, directory)

    @classmethod
    def _extend(
        cls, directory: Path, manifest: dict, source: DatasetSource, size: int, progress: bool, keep: int
    ) -> None:
        """Keep the first `keep` episodes, adopt recognised appended ones, decode the dataset's new ones."""
        changed = False
        for i in range(keep):
            entry = manifest["episodes"][i]
            if entry["source"] != "dataset":  # an appended episode the dataset now holds
                entry.update(source="dataset", fingerprint=source.fingerprints[i])
                changed = True
        if keep < len(manifest["episodes"]):  # appended episodes the dataset does not hold: dropped
            manifest["episodes"] = manifest["episodes"][:keep]
            manifest["num_frames"] = int(sum(e["length"] for e in manifest["episodes"]))
            changed = True
        if changed:
            _write_manifest(directory, manifest)
        if keep < len(source.episodes):
            cls._decode_into(directory, manifest, source, size, progress, first=keep)

    @classmethod
    def _decode_into(
        cls, directory: Path, manifest: dict, source: DatasetSource, size: int, progress: bool, first: int
    ) -> None:
        # lazy: rich (with mvd_pipeline.progress) costs ~0.1-0.4 s (measured); only a (re)build draws a bar
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        from mvd_pipeline.progress import console

        todo = list(range(first, len(source.episodes)))
        resized = [v for v in source.views if tuple(source.source_shapes[v]) != (size, size)]
        if resized:
            shapes = ", ".join(f"{v} {source.source_shapes[v][0]}x{source.source_shapes[v][1]}" for v in resized)
            crop = any(source.source_shapes[v][0] != source.source_shapes[v][1] for v in resized)
            console.print(
                f"resizing {shapes} to {size}x{size} (the model's size"
                f"{'; non-square frames centre-cropped first' if crop else ''}, cv2 INTER_AREA)"
            )
        files = {name: open(directory / name, "r+b") for name in _FILES}
        reader = EpisodeReader(source, size)
        bar = Progress(
            TextColumn("[bold]decoding {task.fields[name]}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("episodes"),
            TextColumn("{task.fields[fps]:>7.0f} frames/s"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=console,
            disable=not progress or not todo,
            transient=False,
        )
        try:
            offset_frames = int(manifest["num_frames"])
            for name, f in files.items():  # drop bytes of an uncommitted earlier build
                f.truncate(offset_frames * manifest["row_bytes"][name])
                f.seek(0, os.SEEK_END)
            since_commit, done_frames, t0 = 0, 0, time.perf_counter()
            with bar:
                task = bar.add_task("decode", total=len(todo), name=source.path.name, fps=0.0)
                for ep in todo:
                    data = reader.read(ep)
                    length = len(data["action"])
                    files["images.u8"].write(np.ascontiguousarray(data["images"]).data)
                    files["action.f32"].write(np.ascontiguousarray(data["action"], np.float32).data)
                    files["reward.f32"].write(np.ascontiguousarray(data["reward"], np.float32).data)
                    files["done.u8"].write(np.ascontiguousarray(data["done"], np.uint8).data)
                    files["truncated.u8"].write(np.ascontiguousarray(data["truncated"], np.uint8).data)
                    manifest["episodes"].append(
                        {
                            "length": length,
                            "source": "dataset",
                            "fingerprint": source.fingerprints[ep],
                            "digest": episode_digest(data["action"], data["reward"]),
                        }
                    )
                    manifest["num_frames"] = int(manifest["num_frames"]) + length
                    since_commit += length
                    done_frames += length
                    if since_commit >= _COMMIT_FRAMES:
                        cls._commit(directory, manifest, files)
                        since_commit = 0
                    bar.update(task, advance=1, fps=done_frames / max(time.perf_counter() - t0, 1e-9))
            cls._commit(directory, manifest, files)
        finally:
            for f in files.values():
                f.close()
            reader.close()

    @staticmethod
    def _commit(directory: Path, manifest: dict, files: dict) -> None:
        for f in files.values():
            f.flush()
            os.fsync(f.fileno())
        _write_manifest(directory, manifest)

    # -- state --------------------------------------------------------------------------------------

    def _refresh(self) -> None:
        m = self._manifest
        lengths = np.asarray([e["length"] for e in m["episodes"]], np.int64)
        starts = (
            np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64) if len(lengths) else np.zeros(0, np.int64)
        )
        lengths.setflags(write=False)
        starts.setflags(write=False)
        self._row_bytes = dict(m["row_bytes"])
        for name in _FILES:
            if name not in self._fds:
                self._fds[name] = os.open(self.directory / name, os.O_RDONLY)
        # one assignment, so a sampler thread never sees lengths and starts of different versions
        self._table = (getattr(self, "version", 0), lengths, starts, int(m["num_frames"]))

    def episode_table(self) -> tuple[int, np.ndarray, np.ndarray]:
        """(version, episode lengths, episode start rows) as one consistent, read-only snapshot."""
        version, lengths, starts, _ = self._table
        return version, lengths, starts

    @property
    def views(self) -> list[str]:
        return list(self._manifest["views"])

    @property
    def image_size(self) -> int:
        return int(self._manifest["image_size"])

    @property
    def fps(self) -> float:
        """The dataset's frames per second (with a task's sim_dt, the action repeat it was recorded at)."""
        return float(self._manifest["config"]["fps"])

    @property
    def action_dim(self) -> int:
        return int(self._manifest["action_dim"])

    @property
    def num_episodes(self) -> int:
        return len(self._table[1])

    @property
    def num_frames(self) -> int:
        return self._table[3]

    @property
    def episode_lengths(self) -> np.ndarray:
        return self._table[1].copy()

    @property
    def episode_starts(self) -> np.ndarray:
        """Global row of each episode's first frame."""
        return self._table[2].copy()

    @property
    def frame_shape(self) -> tuple[int, int, int, int]:
        """(V, 3, H, W) of one cached frame."""
        return (len(self.views), 3, self.image_size, self.image_size)

    def _memmap(self, name: str, dtype, shape_tail: tuple) -> np.ndarray:
        n = self.num_frames
        if n == 0:
            return np.zeros((0, *shape_tail), dtype)
        return np.memmap(self.directory / name, dtype=dtype, mode="r", shape=(n, *shape_tail))

    @property
    def images(self) -> np.ndarray:
        """(N, V, 3, H, W) uint8, memory-mapped (read-only)."""
        return self._memmap("images.u8", np.uint8, self.frame_shape)

    @property
    def actions(self) -> np.ndarray:
        """(N, A) float32: row t's action (taken at t; *not* shifted)."""
        return self._memmap("action.f32", np.float32, (self.action_dim,))

    def episode(self, index: int) -> dict[str, np.ndarray]:
        """All cached rows of one episode (in RAM): images, action, reward, done, truncated."""
        _, lengths, starts, _ = self._table
        s, n = int(starts[index]), int(lengths[index])
        out = {}
        for name, key, dtype in (
            ("images.u8", "images", np.uint8),
            ("action.f32", "action", np.float32),
            ("reward.f32", "reward", np.float32),
            ("done.u8", "done", np.uint8),
            ("truncated.u8", "truncated", np.uint8),
        ):
            buf = np.empty(n * self._row_bytes[name], np.uint8)
            self.read_rows(name, s, n, buf)
            out[key] = buf.view(dtype)
        out["images"] = out["images"].reshape(n, *self.frame_shape)
        out["action"] = out["action"].reshape(n, self.action_dim)
        out["done"] = out["done"].astype(bool)
        out["truncated"] = out["truncated"].astype(bool)
        return out

    def read_rows(self, name: str, start: int, count: int, out: np.ndarray) -> None:
        """Copy rows [start, start+count) of file `name` into the C-contiguous buffer `out` (pread)."""
        view = memoryview(out).cast("B")
        want = count * self._row_bytes[name]
        if view.nbytes < want:
            raise ValueError("buffer too small")
        offset, got = start * self._row_bytes[name], 0
        fd = self._fds[name]
        while got < want:
            n = os.preadv(fd, [view[got:want]], offset + got)
            if n <= 0:
                raise OSError(f"short read from {self.directory / name}")
            got += n

    # -- appending ----------------------------------------------------------------------------------

    def append_episode(self, record) -> int:
        """Add an in-memory episode (an `EpisodeRecord` in LeRobot's row convention) without decoding.

        For the finetune stage: a fresh rollout reaches the sampler at once; write it to the dataset
        as well (the writer), and the next `load_or_build` recognises it. Returns its episode index.
        """
        views = self.views
        missing = [v for v in views if v not in record.images]
        if missing:
            raise UserError(f"the episode lacks camera(s) {', '.join(missing)}; the cache holds {', '.join(views)}")
        length = len(record.action)
        if length == 0:
            raise UserError("cannot append an empty episode")
        action = np.asarray(record.action, np.float32).reshape(length, -1)
        if action.shape[1] != self.action_dim:
            raise UserError(f"the episode's actions have {action.shape[1]} dimensions, the cache {self.action_dim}")
        size = self.image_size
        frames = []
        for v in views:
            img = np.asarray(record.images[v])
            if img.dtype != np.uint8 or img.ndim != 4 or img.shape[-1] != 3 or len(img) != length:
                raise UserError(
                    f"camera {v} of the episode must be ({length}, H, W, 3) uint8, not {img.shape} {img.dtype}"
                )
            if img.shape[1:3] != (size, size):
                img = to_square(img, size)
            frames.append(img.transpose(0, 3, 1, 2))
        images = np.ascontiguousarray(np.stack(frames, axis=1))
        reward = np.asarray(record.reward, np.float32).reshape(length)
        done = np.asarray(record.done, bool).reshape(length).astype(np.uint8)
        truncated = np.asarray(record.truncated, bool).reshape(length).astype(np.uint8)
        base = self.directory.parent
        with _locked(base):
            manifest = self._read_manifest(self.directory)
            if manifest is None or manifest["config"] != self._manifest["config"]:
                raise UserError(
                    f"the episode cache {self.directory} was rebuilt or removed by another process; open it again"
                )
            files = {name: open(self.directory / name, "r+b") for name in _FILES}
            try:
                n = int(manifest["num_frames"])
                for name, data in (
                    ("images.u8", images),
                    ("action.f32", action),
                    ("reward.f32", reward),
                    ("done.u8", done),
                    ("truncated.u8", truncated),
                ):
                    f = files[name]
                    f.truncate(n * manifest["row_bytes"][name])
                    f.seek(0, os.SEEK_END)
                    f.write(np.ascontiguousarray(data).data)
                manifest["episodes"].append(
                    {
                        "length": length,
                        "source": "appended",
                        "fingerprint": None,
                        "digest": episode_digest(action, reward),
                    }
                )
                manifest["num_frames"] = n + length
                self._commit(self.directory, manifest, files)
            finally:
                for f in files.values():
                    f.close()
        self._manifest = manifest
        self.version += 1
        self._refresh()
        return self.num_episodes - 1

    def close(self) -> None:
        for fd in self._fds.values():
            try:
                os.close(fd)
            except OSError:
                pass
        self._fds = {}

    def __del__(self):
        self.close()

    def __repr__(self) -> str:
        return (
            f"EpisodeCache({self.directory}, episodes={self.num_episodes}, frames={self.num_frames}, "
            f"views={self.views}, size={self.image_size})"
        )


def split_episodes(n: int, holdout_fraction: float = 0.1, seed: int = 0) -> tuple[list[int], list[int]]:
    """Split episode indices 0..n-1 into (train, held_out), seeded; both non-empty when n >= 2."""
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise UserError(f"cannot split {n} episodes; the dataset needs at least one episode")
    if not 0.0 <= float(holdout_fraction) < 1.0:
        raise UserError(f"held-out fraction must be in [0, 1), not {holdout_fraction}")
    k = int(round(n * float(holdout_fraction)))
    if holdout_fraction > 0 and n >= 2:
        k = min(max(k, 1), n - 1)
    else:
        k = 0
    order = np.random.default_rng(seed).permutation(n)
    return sorted(int(i) for i in order[k:]), sorted(int(i) for i in order[:k])


__all__ = ["EpisodeCache", "dataset_image_size", "split_episodes"]
