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
import hashlib
import json
import os
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvd_pipeline.atomic import write_text_atomic
from mvd_pipeline.data.features import ACTION, DONE, REWARD, TRUNCATED, image_key, views_of
from mvd_pipeline.data.writer import check_metadata, is_lerobot_dataset, read_info, sidecar
from mvd_pipeline.envs.base import IMAGE_SIZE, model_image_size
from mvd_pipeline.errors import UserError

CACHE_FORMAT = 1
DEFAULT_IMAGE_SIZE = IMAGE_SIZE
MIN_IMAGE_SIZE = 16
TOLERANCE_S = 1e-4  # lerobot's default timestamp tolerance
_DECODE_CHUNK = 256  # frames decoded (and resized) at a time
_COMMIT_FRAMES = 20_000  # a long build commits (fsync + manifest) at least this often: a kill keeps the rest
_FILES = {  # file name -> dtype
    "images.u8": np.uint8,
    "action.f32": np.float32,
    "reward.f32": np.float32,
    "done.u8": np.uint8,
    "truncated.u8": np.uint8,
}


# ------------------------------------------------------------------------------------------------
# Finding the dataset


def open_dataset(spec: str | Path, root: str | Path = "datasets") -> Path:
    """A LeRobot dataset folder from a local path or a Hub repo id `USER/NAME`.

    A path that holds `meta/info.json` is used as it is; otherwise `spec` is taken as a repo id and
    the dataset is `ROOT/USER/NAME`, pulled from the Hub into it when not present (offline this is
    the one-line error of `mvd pull`).
    """
    path = Path(spec).expanduser()
    if is_lerobot_dataset(path):
        return path
    if isinstance(spec, str) and is_lerobot_dataset(Path(root) / spec):
        return Path(root) / spec
    if path.exists():
        raise UserError(
            f"{path} is not a LeRobot dataset (no meta/info.json); pass a dataset folder or a Hub repo id USER/NAME"
        )
    from mvd_pipeline.data.collect import _REPO_ID
    from mvd_pipeline.data.hub import pull_dataset

    if not isinstance(spec, str) or not _REPO_ID.match(spec):
        raise UserError(
            f"dataset {str(spec)!r} not found: it is neither a folder nor a Hub repo id USER/NAME; check the path"
        )
    return pull_dataset(spec, root)


def check_image_size(image_size) -> int:
    """The model's image size as one int (square images), or a UserError saying why not."""
    if isinstance(image_size, (tuple, list)):
        if len(image_size) != 2 or image_size[0] != image_size[1]:
            raise UserError(
                f"image size {tuple(image_size)} is not square; the world model needs square "
                "images, pass one number such as 64"
            )
        image_size = image_size[0]
    if isinstance(image_size, bool) or not isinstance(image_size, (int, np.integer)):
        raise UserError(f"image size must be a whole number of pixels, not {image_size!r}; use e.g. 64")
    if image_size < MIN_IMAGE_SIZE:
        raise UserError(f"image size {image_size} is too small (the minimum is {MIN_IMAGE_SIZE} pixels); use e.g. 64")
    return int(image_size)


def _camera_shape(features: dict, view: str, dataset_name: str) -> tuple[int, int]:
    """(height, width) of a camera feature stored HWC or CHW; a UserError if it is no usable RGB image."""
    shape = tuple(features[image_key(view)]["shape"])
    names = features[image_key(view)].get("names") or ["height", "width", "channels"]
    if len(shape) != 3:
        raise UserError(f"camera {view} of {dataset_name} has shape {shape}, not (H, W, 3); it cannot be used")
    if list(names)[:1] == ["channels"] or (shape[0] == 3 and shape[2] != 3):
        shape = (shape[1], shape[2], shape[0])
    if shape[2] != 3:
        raise UserError(f"camera {view} of {dataset_name} has {shape[2]} channels, not 3 (RGB); choose other --views")
    if min(shape[0], shape[1]) < MIN_IMAGE_SIZE:
        raise UserError(
            f"camera {view} of {dataset_name} is {shape[0]}x{shape[1]}, smaller than "
            f"{MIN_IMAGE_SIZE} pixels; it cannot be used"
        )
    return int(shape[0]), int(shape[1])


def dataset_image_size(dataset: Path, views: list[str] | None = None) -> int:
    """The size a model trains at on this dataset: its cameras' own (square, the same for every chosen
    view, and one the model's convolutions take), else the paper's 64 (frames are then resized)."""
    features = read_info(dataset)["features"]
    shapes = {_camera_shape(features, v, dataset.name) for v in views or views_of(features) if image_key(v) in features}
    if len(shapes) == 1:
        ((h, w),) = shapes
        if h == w and model_image_size(int(h)):
            return int(h)
    return IMAGE_SIZE


# ------------------------------------------------------------------------------------------------
# What a dataset holds


@dataclass
class _Source:
    """The parts of a dataset the cache depends on, read from its metadata (no frames decoded)."""

    path: Path
    info: dict
    views: list[str]
    episodes: list[dict]  # rows of meta/episodes (stats columns included), in episode order
    fingerprints: list[str]
    action_dim: int
    source_shapes: dict[str, tuple[int, int]]  # view -> (H, W) on disk
    config: dict  # everything the cache layout depends on, besides the episodes

    @property
    def fps(self) -> float:
        return float(self.info["fps"])

    def stored_as(self, view: str) -> str:
        return self.info["features"][image_key(view)]["dtype"]


def _fingerprint_columns(columns: list[str], views: list[str]) -> list[str]:
    keep = []
    relevant = [image_key(v) for v in views] + [ACTION, REWARD, DONE, TRUNCATED]
    for c in columns:
        if c in (
            "episode_index",
            "length",
            "dataset_from_index",
            "dataset_to_index",
            "data/chunk_index",
            "data/file_index",
        ):
            keep.append(c)
        elif c.startswith("videos/") and any(c.startswith(f"videos/{k}/") for k in relevant):
            keep.append(c)
        elif (
            c.startswith("stats/")
            and any(c.startswith(f"stats/{k}/") for k in relevant)
            and c.rsplit("/", 1)[1] in ("min", "max", "mean", "std", "count")
        ):
            keep.append(c)
    return keep


def _read_source(path: Path, views: list[str] | None, image_size: int) -> _Source:
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not is_lerobot_dataset(path):
        raise UserError(f"{path} is not a LeRobot dataset (no meta/info.json); pass a dataset folder")
    check_metadata(path)
    info = read_info(path)
    features = info["features"]
    fps = float(info["fps"])
    available = views_of(features)
    if not available:
        raise UserError(
            f"{path} has no camera (no observation.images.* feature); the world model needs at least one view"
        )
    if views is None:
        chosen = list(available)
    else:
        if isinstance(views, str):
            views = [v for v in views.split(",") if v]
        chosen = list(views)
        unknown = [v for v in chosen if v not in available]
        if unknown:
            raise UserError(
                f"unknown view(s) {', '.join(unknown)} for {path.name}; its cameras are {', '.join(available)}"
            )
        if len(set(chosen)) != len(chosen) or not chosen:
            raise UserError(
                f"views {chosen} must name each camera once, at least one; its cameras are {', '.join(available)}"
            )
    if ACTION not in features:
        raise UserError(f"{path} has no 'action' feature; the world model needs the actions")
    action_dim = int(np.prod(features[ACTION]["shape"]))
    shapes = {v: _camera_shape(features, v, path.name) for v in chosen}

    files = sorted((path / "meta" / "episodes").glob("*/*.parquet"))
    episodes: list[dict] = []
    for f in files:
        try:
            table = pq.read_table(f)
        except (OSError, pa.ArrowException) as e:
            raise _corrupt(f, e) from e
        cols = _fingerprint_columns(table.column_names, chosen)
        episodes.extend(table.select(cols).to_pylist())
    total = int(info.get("total_episodes", len(episodes)))
    if len(episodes) < total:
        raise UserError(
            f"{path} lists {total} episodes in meta/info.json but meta/episodes holds "
            f"{len(episodes)}; the dataset is incomplete, re-download or re-collect it"
        )
    episodes = sorted(episodes, key=lambda e: e["episode_index"])[:total]
    if [e["episode_index"] for e in episodes] != list(range(len(episodes))):
        raise UserError(
            f"{path}: episode indices in meta/episodes are not 0..{len(episodes) - 1}; the dataset is damaged"
        )
    fingerprints = [
        hashlib.sha1(json.dumps(e, sort_keys=True, default=str).encode()).hexdigest()[:20] for e in episodes
    ]
    config = {
        "format": CACHE_FORMAT,
        "fps": fps,
        "views": chosen,
        "image_size": image_size,
        "features": {
            k: {"dtype": features[k]["dtype"], "shape": list(features[k]["shape"])}
            for k in [image_key(v) for v in chosen] + [ACTION, REWARD, DONE, TRUNCATED]
            if k in features
        },
    }
    return _Source(
        path=path,
        info=info,
        views=chosen,
        episodes=episodes,
        fingerprints=fingerprints,
        action_dim=action_dim,
        source_shapes=shapes,
        config=config,
    )


def _config_key(config: dict) -> str:
    return hashlib.sha1(json.dumps(config, sort_keys=True).encode()).hexdigest()[:12]


def _corrupt(file: Path, error: BaseException) -> UserError:
    cause = str(error).splitlines()[0] if str(error) else type(error).__name__
    return UserError(
        f"cannot read {file}: {type(error).__name__}: {cause[:200]}; the file is corrupt or "
        "truncated, re-download or re-collect the dataset"
    )


def _to_square(frames_hwc: np.ndarray, size: int) -> np.ndarray:
    """(L, H, W, 3) uint8 -> (L, S, S, 3): centre-crop to square if needed, then cv2 INTER_AREA to S."""
    import cv2

    _, h, w, _ = frames_hwc.shape
    if h != w:
        m = min(h, w)
        top, left = (h - m) // 2, (w - m) // 2
        frames_hwc = frames_hwc[:, top : top + m, left : left + m]
    if frames_hwc.shape[1] == size:
        return frames_hwc
    return np.stack(
        [cv2.resize(np.ascontiguousarray(f), (size, size), interpolation=cv2.INTER_AREA) for f in frames_hwc]
    )


def _column_array(column, length: int) -> np.ndarray:
    """A parquet column as (length, k): lerobot stores (1,)-shaped features as scalars, others as lists."""
    import pyarrow as pa
    import pyarrow.compute as pc

    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks()
    while (
        pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) or pa.types.is_large_list(column.type)
    ):
        column = pc.list_flatten(column)
    return column.to_numpy(zero_copy_only=False).reshape(length, -1)


def _digest(action: np.ndarray, reward: np.ndarray) -> str:
    h = hashlib.sha1(np.ascontiguousarray(action, np.float32).tobytes())
    h.update(np.ascontiguousarray(reward, np.float32).tobytes())
    return h.hexdigest()[:20]


# ------------------------------------------------------------------------------------------------
# Decoding episodes through lerobot's reading path


class _EpisodeReader:
    """Yields decoded episodes (images (L, V, 3, S, S) uint8 plus the row arrays) of one dataset."""

    def __init__(self, source: _Source, image_size: int):
        self.source = source
        self.size = image_size
        self._decode_pool = ThreadPoolExecutor(max_workers=max(1, min(len(source.views), 2)))
        self._data_file: Path | None = None
        self._pending: dict[int, list] = {}  # episode -> row tables read ahead from the open file

    def close(self) -> None:
        self._decode_pool.shutdown(wait=True)
        try:
            from lerobot.datasets.video_utils import _default_decoder_cache

            _default_decoder_cache.clear()  # lerobot keeps decoders (and their files) open otherwise
        except ImportError:
            pass

    # -- rows from parquet ------------------------------------------------------------------------

    def _columns(self) -> list[str]:
        features = self.source.info["features"]
        cols = ["episode_index", "frame_index", "timestamp", ACTION]
        cols += [k for k in (REWARD, DONE, TRUNCATED) if k in features]
        cols += [image_key(v) for v in self.source.views if self.source.stored_as(v) == "image"]
        return cols

    def _rows(self, ep: int):
        """The rows of episode `ep` as one pyarrow table (streaming through its data file)."""
        import pyarrow as pa
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        meta = self.source.episodes[ep]
        file = self.source.path / self.source.info["data_path"].format(
            chunk_index=meta["data/chunk_index"], file_index=meta["data/file_index"]
        )
        if file != self._data_file:
            self._data_file, self._pending = file, {}
            try:
                self._pf = pq.ParquetFile(file)
                self._groups = iter(range(self._pf.metadata.num_row_groups))
            except (OSError, pa.ArrowException) as e:
                raise _corrupt(file, e) from e
        length = int(meta["length"])
        while sum(len(t) for t in self._pending.get(ep, [])) < length:
            group = next(self._groups, None)
            if group is None:
                break
            try:
                if not self._group_may_hold(group, ep):
                    continue
                table = self._pf.read_row_group(group, columns=self._columns())
            except (OSError, pa.ArrowException) as e:
                raise _corrupt(file, e) from e
            index = table.column("episode_index").to_numpy()
            for e in np.unique(index):
                if int(e) >= ep:
                    self._pending.setdefault(int(e), []).append(
                        table.filter(pc.equal(table.column("episode_index"), e))
                    )
        parts = self._pending.pop(ep, [])
        table = pa.concat_tables(parts) if parts else None
        if table is None or len(table) != length:
            got = 0 if table is None else len(table)
            raise UserError(
                f"cannot read episode {ep} from {file}: {got} rows found, meta/episodes says "
                f"{length}; the file is truncated or does not match, re-download or re-collect "
                "the dataset"
            )
        return file, table

    def _group_may_hold(self, group: int, ep: int) -> bool:
        rg = self._pf.metadata.row_group(group)
        names = [rg.column(i).path_in_schema for i in range(rg.num_columns)]
        if "episode_index" not in names:
            return True
        stats = rg.column(names.index("episode_index")).statistics
        if stats is None or not stats.has_min_max:
            return True
        return stats.max >= ep  # episodes are in order: groups wholly before `ep` are skipped

    # -- frames -------------------------------------------------------------------------------------

    def _video_chunks(self, ep: int, view: str, timestamps: np.ndarray):
        """(n, H, W, 3) uint8 pieces of one episode's frames, decoded by lerobot (all timestamps of a
        piece at once), so that a long episode of large frames is never whole in RAM."""
        from lerobot.datasets.video_utils import decode_video_frames

        key = image_key(view)
        meta = self.source.episodes[ep]
        file = self.source.path / self.source.info["video_path"].format(
            video_key=key, chunk_index=meta[f"videos/{key}/chunk_index"], file_index=meta[f"videos/{key}/file_index"]
        )
        if not file.is_file():
            raise UserError(f"video file {file} of episode {ep} is missing; re-download or re-collect the dataset")
        shifted = (float(meta[f"videos/{key}/from_timestamp"]) + timestamps.astype(np.float64)).tolist()
        for i in range(0, len(shifted), _DECODE_CHUNK):
            part = shifted[i : i + _DECODE_CHUNK]
            try:
                frames = decode_video_frames(file, part, TOLERANCE_S, None, return_uint8=True)
            except UserError:
                raise
            except Exception as e:  # noqa: BLE001 - a truncated/corrupt mp4 fails in many ways
                raise _corrupt(file, e) from e
            if len(frames) != len(part):
                raise _corrupt(file, ValueError(f"{len(frames)} frames decoded for {len(part)} rows"))
            yield frames.numpy().transpose(0, 2, 3, 1)  # lerobot gives (n, 3, H, W)

    def _png_chunks(self, file: Path, table, view: str):
        import datasets

        decoder = datasets.Image()  # the feature lerobot's hf_dataset decodes image columns with
        column = table.column(image_key(view))
        for i in range(0, len(table), _DECODE_CHUNK):
            try:
                yield np.stack(
                    [
                        np.asarray(decoder.decode_example(item).convert("RGB"), dtype=np.uint8)
                        for item in column.slice(i, _DECODE_CHUNK).to_pylist()
                    ]
                )
            except Exception as e:  # noqa: BLE001 - PIL raises several types for a broken PNG
                raise _corrupt(file, e) from e

    def read(self, ep: int) -> dict:
        """Episode `ep`: images (L, V, 3, S, S) uint8, action (L, A), reward, done, truncated (L,)."""
        file, table = self._rows(ep)
        length = len(table)
        features = self.source.info["features"]
        frame_index = table.column("frame_index").to_numpy()
        if not np.array_equal(frame_index, np.arange(length)):
            raise UserError(
                f"episode {ep} in {file} has frame indices that are not 0..{length - 1}; the dataset is damaged"
            )
        timestamps = table.column("timestamp").to_numpy()

        images = np.empty((length, len(self.source.views), 3, self.size, self.size), np.uint8)

        def one_view(j: int, view: str) -> None:
            if self.source.stored_as(view) == "video":
                chunks = self._video_chunks(ep, view, timestamps)
            else:
                chunks = self._png_chunks(file, table, view)
            done = 0
            for frames in chunks:
                if frames.shape[1:3] != self.source.source_shapes[view]:
                    raise UserError(
                        f"camera {view} of episode {ep} decodes to {frames.shape[1]}x"
                        f"{frames.shape[2]}, meta/info.json says {self.source.source_shapes[view]}; "
                        "the dataset is damaged"
                    )
                n = len(frames)
                images[done : done + n, j] = _to_square(frames, self.size).transpose(0, 3, 1, 2)
                done += n

        list(self._decode_pool.map(one_view, range(len(self.source.views)), self.source.views))

        def column(name, dtype, width=None):
            if name not in features:
                return np.zeros((length,) if width is None else (length, width), dtype)
            values = _column_array(table.column(name), length).astype(dtype)
            return values if width is not None else values[:, 0]

        return {
            "images": images,
            "action": column(ACTION, np.float32, self.source.action_dim),
            "reward": column(REWARD, np.float32),
            "done": column(DONE, np.uint8),
            "truncated": column(TRUNCATED, np.uint8),
        }

    def read_rows_only(self, ep: int) -> tuple[np.ndarray, np.ndarray]:
        """Actions and rewards of episode `ep` (no image decoding): used to recognise appended episodes."""
        import pyarrow.parquet as pq

        meta = self.source.episodes[ep]
        file = self.source.path / self.source.info["data_path"].format(
            chunk_index=meta["data/chunk_index"], file_index=meta["data/file_index"]
        )
        cols = [ACTION] + ([REWARD] if REWARD in self.source.info["features"] else [])
        try:
            table = pq.read_table(file, columns=cols, filters=[("episode_index", "=", ep)])
        except Exception as e:  # noqa: BLE001
            raise _corrupt(file, e) from e
        action = _column_array(table.column(ACTION), len(table)).astype(np.float32)
        reward = (
            _column_array(table.column(REWARD), len(table))[:, 0].astype(np.float32)
            if REWARD in cols
            else np.zeros(len(table), np.float32)
        )
        return action, reward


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
        views: list[str] | str | None = None,
        image_size=DEFAULT_IMAGE_SIZE,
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
        source = _read_source(path, views, size)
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
        directory = base / f"v{len(source.views)}-{size}px-{_config_key(source.config)}"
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
    def _matching_prefix(manifest: dict, source: _Source) -> int:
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
                    reader = reader or _EpisodeReader(source, manifest["config"]["image_size"])
                    action, reward = reader.read_rows_only(i)
                    if _digest(action, reward) != entry["digest"]:
                        break
                keep += 1
        finally:
            if reader is not None:
                reader.close()
        return keep

    @classmethod
    def _new_manifest(cls, source: _Source, size: int) -> dict:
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
    def _build(cls, directory: Path, source: _Source, size: int, progress: bool) -> None:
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
    def _extend(cls, directory: Path, manifest: dict, source: _Source, size: int, progress: bool, keep: int) -> None:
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
        cls, directory: Path, manifest: dict, source: _Source, size: int, progress: bool, first: int
    ) -> None:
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
        reader = _EpisodeReader(source, size)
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
                            "digest": _digest(data["action"], data["reward"]),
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
                img = _to_square(img, size)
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
                    {"length": length, "source": "appended", "fingerprint": None, "digest": _digest(action, reward)}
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


__all__ = [
    "EpisodeCache",
    "open_dataset",
    "split_episodes",
    "check_image_size",
    "dataset_image_size",
    "DEFAULT_IMAGE_SIZE",
]
