"""Reading a LeRobot dataset's episodes through lerobot's own path, for the episode cache.

What a dataset holds (its metadata, read without decoding a frame: `read_source`) and the decoding
of one episode at a time (`EpisodeReader`): `lerobot.datasets.video_utils.decode_video_frames` over
all the timestamps of an episode at once for videos, the `datasets.Image` feature for images stored
in parquet, the parquet data files for actions, rewards and states. Frames of another size than the
model's are resized here (cv2 INTER_AREA, non-square ones centre-cropped first).
"""

from __future__ import annotations

import hashlib
import json
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvd_pipeline.data.features import ACTION, DONE, REWARD, TRUNCATED, image_key, views_of
from mvd_pipeline.data.metadata import check_metadata, is_lerobot_dataset, read_info
from mvd_pipeline.errors import UserError
from mvd_pipeline.image_size import IMAGE_SIZE, MIN_IMAGE_SIZE, model_image_size
from mvd_pipeline.views import check_views

CACHE_FORMAT = 1  # part of every cache key: bump it when decoding or the cache layout changes
TOLERANCE_S = 1e-4  # lerobot's default timestamp tolerance
_DECODE_CHUNK = 256  # frames decoded (and resized) at a time

# ------------------------------------------------------------------------------------------------
# Finding the dataset


def camera_shape(features: dict, view: str, dataset_name: str) -> tuple[int, int]:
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


def stored_image_size(features: dict, views: list[str] | None, dataset_name: str) -> int | None:
    """The side of the chosen cameras' frames on disk when they are square and all alike, else None."""
    shapes = {camera_shape(features, v, dataset_name) for v in views or views_of(features) if image_key(v) in features}
    if len(shapes) == 1:
        ((h, w),) = shapes
        if h == w:
            return int(h)
    return None


def dataset_image_size(dataset: Path, views: list[str] | None = None) -> int:
    """The size a model trains at on this dataset: its cameras' own (square, the same for every chosen
    view, and one the model's convolutions take), else the paper's 64 (frames are then resized)."""
    size = stored_image_size(read_info(dataset)["features"], views, dataset.name)
    return size if size is not None and model_image_size(size) else IMAGE_SIZE


# ------------------------------------------------------------------------------------------------
# What a dataset holds


@dataclass
class DatasetSource:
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


def read_source(path: Path, views: list[str] | None, image_size: int) -> DatasetSource:
    # lazy: pyarrow costs ~0.1-0.5 s beyond this module's imports (measured); stages.agent_policy and runs.probe
    # import this module for to_square and the error text without reading any parquet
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
    chosen = list(available if views is None else check_views(views, available, path.name, "choose other --views"))
    if ACTION not in features:
        raise UserError(f"{path} has no 'action' feature; the world model needs the actions")
    action_dim = int(np.prod(features[ACTION]["shape"]))
    shapes = {v: camera_shape(features, v, path.name) for v in chosen}

    files = sorted((path / "meta" / "episodes").glob("*/*.parquet"))
    episodes: list[dict] = []
    for f in files:
        try:
            table = pq.read_table(f)
        except (OSError, pa.ArrowException) as e:
            raise corrupt_file_error(f, e) from e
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
    return DatasetSource(
        path=path,
        info=info,
        views=chosen,
        episodes=episodes,
        fingerprints=fingerprints,
        action_dim=action_dim,
        source_shapes=shapes,
        config=config,
    )


def config_key(config: dict) -> str:
    return hashlib.sha1(json.dumps(config, sort_keys=True).encode()).hexdigest()[:12]


def corrupt_file_error(file: Path, error: BaseException) -> UserError:
    cause = str(error).splitlines()[0] if str(error) else type(error).__name__
    return UserError(
        f"cannot read {file}: {type(error).__name__}: {cause[:200]}; the file is corrupt or "
        "truncated, re-download or re-collect the dataset"
    )


def to_square(frames_hwc: np.ndarray, size: int) -> np.ndarray:
    """(L, H, W, 3) uint8 -> (L, S, S, 3): centre-crop to square if needed, then cv2 INTER_AREA to S."""
    import cv2  # lazy: ~0.1-0.2 s (measured); only frames of another size are resized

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


def column_array(column, length: int) -> np.ndarray:
    """A parquet column as (length, k): lerobot stores (1,)-shaped features as scalars, others as lists."""
    import pyarrow as pa  # lazy: as read_source's
    import pyarrow.compute as pc

    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks()
    while (
        pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) or pa.types.is_large_list(column.type)
    ):
        column = pc.list_flatten(column)
    return column.to_numpy(zero_copy_only=False).reshape(length, -1)


def episode_digest(action: np.ndarray, reward: np.ndarray) -> str:
    h = hashlib.sha1(np.ascontiguousarray(action, np.float32).tobytes())
    h.update(np.ascontiguousarray(reward, np.float32).tobytes())
    return h.hexdigest()[:20]


# ------------------------------------------------------------------------------------------------
# Decoding episodes through lerobot's reading path


class EpisodeReader:
    """Yields decoded episodes (images (L, V, 3, S, S) uint8 plus the row arrays) of one dataset."""

    def __init__(self, source: DatasetSource, image_size: int):
        self.source = source
        self.size = image_size
        self._decode_pool = ThreadPoolExecutor(max_workers=max(1, min(len(source.views), 2)))
        self._data_file: Path | None = None
        self._pending: dict[int, list] = {}  # episode -> row tables read ahead from the open file

    def close(self) -> None:
        self._decode_pool.shutdown(wait=True)
        try:  # lazy: lerobot's video decoding costs ~3 s beyond torch (measured)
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
        import pyarrow as pa  # lazy: as read_source's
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
                raise corrupt_file_error(file, e) from e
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
                raise corrupt_file_error(file, e) from e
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
        from lerobot.datasets.video_utils import decode_video_frames  # lazy: as close()'s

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
                raise corrupt_file_error(file, e) from e
            if len(frames) != len(part):
                raise corrupt_file_error(file, ValueError(f"{len(frames)} frames decoded for {len(part)} rows"))
            yield frames.numpy().transpose(0, 2, 3, 1)  # lerobot gives (n, 3, H, W)

    def _png_chunks(self, file: Path, table, view: str):
        import datasets  # lazy: ~1.2 s beyond torch (measured); PNG-stored datasets only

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
                raise corrupt_file_error(file, e) from e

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
                images[done : done + n, j] = to_square(frames, self.size).transpose(0, 3, 1, 2)
                done += n

        list(self._decode_pool.map(one_view, range(len(self.source.views)), self.source.views))

        def column(name, dtype, width=None):
            if name not in features:
                return np.zeros((length,) if width is None else (length, width), dtype)
            values = column_array(table.column(name), length).astype(dtype)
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
        import pyarrow.parquet as pq  # lazy: as read_source's

        meta = self.source.episodes[ep]
        file = self.source.path / self.source.info["data_path"].format(
            chunk_index=meta["data/chunk_index"], file_index=meta["data/file_index"]
        )
        cols = [ACTION] + ([REWARD] if REWARD in self.source.info["features"] else [])
        try:
            table = pq.read_table(file, columns=cols, filters=[("episode_index", "=", ep)])
        except Exception as e:  # noqa: BLE001
            raise corrupt_file_error(file, e) from e
        action = column_array(table.column(ACTION), len(table)).astype(np.float32)
        reward = (
            column_array(table.column(REWARD), len(table))[:, 0].astype(np.float32)
            if REWARD in cols
            else np.zeros(len(table), np.float32)
        )
        return action, reward
