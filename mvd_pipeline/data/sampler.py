"""The sequence sampler: random windows of T consecutive steps from an `EpisodeCache`, as torch batches.

A batch (what the world model consumes, one step = (x_t, a_{t-1}, r_t, first_t))::

    images       (B, T, V, 3, H, W) uint8   x_t, every view; convert to float on the device
    action       (B, T, A) float32          a_{t-1}: the action that led to x_t (0 where is_first)
    reward       (B, T) float32             r_t: the reward received on arriving at x_t (0 where is_first)
    is_first     (B, T) bool                x_t is its episode's first frame (frame_index 0)
    is_terminal  (B, T) bool                the step into x_t ended the episode by termination
                                            (not by the time limit)
    view_mask    (B, T, V) bool             all True (a camera present); only with view_mask=True
    episode_index (B,) int64, frame_index (B, T) int64: where each window came from

Time alignment. A LeRobot row t holds the observation at t, the action taken at t and `next.reward`
received after it. So the model's action[t] = row[t-1].action and reward[t] = row[t-1].next.reward,
also at a window's first step when that is not the episode's first frame (the sampler reads the row
before the window). The *last* row's `next.reward` (and its `next.done`) have no following observation
in LeRobot's convention, so no step carries them: they are dropped. For the same reason is_terminal is
True only where a dataset stores an observation after a terminating row (practically never, and never
for DMC, whose episodes end by the time limit).

Windows never cross episodes and are uniform over all valid starts (an episode of length L has
L - T + 1). Episodes shorter than T are left out with a warning. Sampling is seeded: the same seed,
cache and arguments give the same batches (with several processes, give each its own seed, e.g.
seed + rank). A background thread prepares `prefetch` batches ahead;
each window is a handful of `pread`s from the cache files straight into the batch's (pinned, on CUDA)
memory, so RAM holds only the batches in flight, whatever the dataset's size; images stay uint8.
"""

from __future__ import annotations

import queue
import threading
import time
import warnings
from collections.abc import Iterator

import numpy as np
import torch

from mvd_pipeline.data.cache import EpisodeCache
from mvd_pipeline.errors import UserError

_storage_use_count = getattr(torch._C, "_storage_Use_Count", None)  # private; without it: no recycling


class SequenceSampler:
    """Random (B, T) windows from an `EpisodeCache`.

    `episodes`: restrict to these episode indices (e.g. the held-out ones from `split_episodes`);
    None means every episode, including ones appended to the cache later (`append_episode`).
    `recent_fraction`, `recent_from`: each window comes from an episode with index >= recent_from with
    probability max(recent_fraction, their share of the valid starts), once there is one (online
    finetuning draws at least this share from its own new episodes; Ball et al. 2023, RLPD).
    `device`: where batches go; on CUDA they are built in pinned memory and copied non-blocking.
    `prefetch`: batches prepared ahead by a background thread (0: build each on `sample()`).
    Use as an iterator (endless) or call `sample()`; `close()` (or `with`) stops the thread.
    """

    def __init__(
        self,
        cache: EpisodeCache,
        batch_size: int,
        seq_len: int,
        seed: int = 0,
        device: str | torch.device = "cpu",
        prefetch: int = 2,
        episodes=None,
        view_mask: bool = False,
        recent_fraction: float = 0.0,
        recent_from: int = 0,
    ):
        for name, value in (("batch size", batch_size), ("sequence length", seq_len)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise UserError(f"{name} must be a positive whole number, not {value!r}")
        if isinstance(prefetch, bool) or not isinstance(prefetch, (int, np.integer)) or prefetch < 0:
            raise UserError(f"prefetch must be 0 or more batches, not {prefetch!r}")
        self.cache = cache
        self.batch_size = int(batch_size)
        self.seq_len = int(seq_len)
        self.seed = seed
        self.device = torch.device(device)
        self.view_mask = view_mask
        self._pin = self.device.type == "cuda"
        if self._pin and not torch.cuda.is_available():
            raise UserError(f"device {device} requested but CUDA is not available; use --device cpu")
        if not 0.0 <= recent_fraction <= 1.0:
            raise UserError(f"the recent fraction must be between 0 and 1, not {recent_fraction!r}")
        self.recent_fraction, self.recent_from = float(recent_fraction), int(recent_from)
        self._rng = np.random.default_rng(seed)
        self._subset = None if episodes is None else self._check_subset(episodes)
        self._table_version = -1
        self._update_table(warn=True)
        self.prefetch = int(prefetch)
        self._queue: queue.Queue | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._pool: list[torch.Tensor] = []  # recycled CPU image buffers (see _image_buffer)

    # -- valid starts -------------------------------------------------------------------------------

    def _check_subset(self, episodes) -> np.ndarray:
        subset = np.asarray(list(episodes), np.int64).reshape(-1)
        bad = subset[(subset < 0) | (subset >= self.cache.num_episodes)]
        if bad.size:
            raise UserError(
                f"episode index {int(bad[0])} is out of range; the cache holds "
                f"{self.cache.num_episodes} episodes (0..{self.cache.num_episodes - 1})"
            )
        if subset.size == 0:
            raise UserError("the episode subset is empty; pass at least one episode index")
        return np.unique(subset)

    def _update_table(self, warn: bool = False) -> None:
        """Recompute the valid starts (after construction and whenever episodes were appended)."""
        version, lengths, starts = self.cache.episode_table()
        where = self.cache.directory
        if len(lengths) == 0:
            raise UserError(f"the dataset is empty (no episodes in {where}); collect some first")
        chosen = np.arange(len(lengths)) if self._subset is None else self._subset
        long_enough = chosen[lengths[chosen] >= self.seq_len]
        if long_enough.size == 0:
            raise UserError(
                f"all {chosen.size} episodes are shorter than the sequence length "
                f"{self.seq_len} (longest {int(lengths[chosen].max())} steps); use a shorter "
                "sequence length or longer episodes"
            )
        if warn and long_enough.size < chosen.size:
            short = chosen.size - long_enough.size
            warnings.warn(
                f"{short} of {chosen.size} episodes are shorter than the sequence length "
                f"{self.seq_len} and are left out",
                UserWarning,
                stacklevel=3,
            )
        self._episodes = long_enough  # eligible episode indices
        self._ep_starts = starts[long_enough]
        counts = lengths[long_enough] - self.seq_len + 1
        self._cum = np.cumsum(counts)  # valid starts, cumulated over the eligible episodes
        older = int(np.searchsorted(long_enough, self.recent_from))  # eligible episodes before recent_from
        self._older_starts = int(self._cum[older - 1]) if older > 0 else 0
        self._table_version = version

    @property
    def num_valid_starts(self) -> int:
        return int(self._cum[-1])

    @property
    def episodes(self) -> np.ndarray:
        """The episodes windows are drawn from (long enough, in the subset)."""
        return self._episodes.copy()

    def draw_starts(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """n windows uniform over all valid starts.

        Returns (episode index, frame index of the window's first step, its global row in the cache).
        """
        if self._table_version != self.cache.episode_table()[0]:
            self._update_table()
        cum, episodes, ep_starts = self._cum, self._episodes, self._ep_starts
        total, older = int(cum[-1]), self._older_starts
        if self.recent_fraction > 0 and 0 < older < total:
            recent = self._rng.random(n) < max(self.recent_fraction, (total - older) / total)
            k = np.where(recent, self._rng.integers(older, total, size=n), self._rng.integers(0, older, size=n))
        else:
            k = self._rng.integers(0, total, size=n)
        j = np.searchsorted(cum, k, side="right")
        offsets = k - np.where(j > 0, cum[j - 1], 0)
        return episodes[j], offsets, ep_starts[j] + offsets

    # -- batches -----------------------------------------------------------------------------------

    def _empty(self, shape, dtype) -> torch.Tensor:
        return torch.empty(shape, dtype=dtype, pin_memory=self._pin)

    def _image_buffer(self, shape) -> torch.Tensor:
        """The images tensor of a new batch: a recycled one on CPU when no batch handed out uses it.

        A fresh 25 MB tensor per batch costs more in page faults than the reads that fill it. The
        pool keeps the buffers; each batch gets a *view* of one, so the buffer's storage counts a
        user for as long as anything (the batch, a slice of it, a numpy view) still refers to it,
        and it is refilled only once nothing does. On CUDA, torch's pinned caching allocator already
        recycles (and waits for in-flight non-blocking copies), so fresh pinned tensors are used.
        """
        if self._pin or _storage_use_count is None:
            return self._empty(shape, torch.uint8)
        for buffer in self._pool:
            if _storage_use_count(buffer.untyped_storage()._cdata) <= 2:  # the pool's + this query's
                return buffer
        buffer = torch.empty(shape, dtype=torch.uint8)
        if len(self._pool) < self.prefetch + 4:
            self._pool.append(buffer)
        return buffer

    def _make_batch(self) -> dict[str, torch.Tensor]:
        cache, b, t = self.cache, self.batch_size, self.seq_len
        a = cache.action_dim
        episodes, offsets, first_rows = self.draw_starts(b)
        images = self._image_buffer((b, t, *cache.frame_shape))
        action = self._empty((b, t, a), torch.float32)
        reward = self._empty((b, t), torch.float32)
        done = np.zeros((b, t), np.uint8)
        truncated = np.zeros((b, t), np.uint8)
        img_np, act_np, rew_np = images.numpy(), action.numpy(), reward.numpy()
        for i in range(b):
            row = int(first_rows[i])
            cache.read_rows("images.u8", row, t, img_np[i])
            # step k of the window gets row (row + k - 1)'s action/reward/flags; at an episode's
            # first frame there is no previous row: zeros.
            lead = 1 if offsets[i] == 0 else 0
            src, n = row - 1 + lead, t - lead
            if lead:
                act_np[i, 0] = 0.0
                rew_np[i, 0] = 0.0
            cache.read_rows("action.f32", src, n, act_np[i, lead:])
            cache.read_rows("reward.f32", src, n, rew_np[i, lead:])
            cache.read_rows("done.u8", src, n, done[i, lead:])
            cache.read_rows("truncated.u8", src, n, truncated[i, lead:])
        frame_index = torch.from_numpy(offsets[:, None] + np.arange(t)[None, :])
        is_first = frame_index == 0
        is_terminal = torch.from_numpy((done == 1) & (truncated == 0))
        batch = {
            "images": images.view(images.shape),
            "action": action,
            "reward": reward,
            "is_first": is_first,
            "is_terminal": is_terminal,
            "episode_index": torch.from_numpy(episodes.copy()),
            "frame_index": frame_index,
        }
        if self.view_mask:
            batch["view_mask"] = torch.ones((b, t, len(cache.views)), dtype=torch.bool)
        return batch

    def _to_device(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        if self.device.type == "cpu":
            return batch
        return {k: v.to(self.device, non_blocking=self._pin) for k, v in batch.items()}

    # -- prefetch thread ---------------------------------------------------------------------------

    def _producer(self) -> None:
        while not self._stop.is_set():
            try:
                item = self._make_batch()
            except BaseException as e:  # noqa: BLE001 - handed to the consumer
                item = e
            while not self._stop.is_set():
                try:
                    self._queue.put(item, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if isinstance(item, BaseException):
                return

    def _start(self) -> None:
        self._queue = queue.Queue(maxsize=self.prefetch)
        self._stop.clear()
        self._thread = threading.Thread(target=self._producer, name="mvd-sampler-prefetch", daemon=True)
        self._thread.start()

    def sample(self) -> dict[str, torch.Tensor]:
        """The next batch (on `device`)."""
        if self.prefetch == 0:
            return self._to_device(self._make_batch())
        if self._thread is None:
            self._start()
        item = self._queue.get()
        if isinstance(item, BaseException):
            self._thread = None
            raise item
        return self._to_device(item)

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        while True:
            yield self.sample()

    def close(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=5)
            self._thread = None
            self._queue = None

    def __enter__(self) -> SequenceSampler:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass


def time_one_batch(sampler: SequenceSampler, batches: int = 20) -> float:
    """Seconds per batch (mean over `batches`, after one warm-up), as seen by a training loop.

    For the pretrain benchmark (the sampler's share of one training step).
    """
    sampler.sample()
    start = time.perf_counter()
    for _ in range(batches):
        batch = sampler.sample()
    if sampler.device.type == "cuda":
        torch.cuda.synchronize(sampler.device)
    del batch
    return (time.perf_counter() - start) / batches


__all__ = ["SequenceSampler", "time_one_batch"]
