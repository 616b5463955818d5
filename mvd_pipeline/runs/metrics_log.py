"""Metrics to `RUN/metrics.jsonl` (one JSON object a line) and TensorBoard event files."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path


class MetricsLog:
    def __init__(self, run_dir: Path, enabled: bool = True):
        self.enabled = enabled
        self.path = Path(run_dir) / "metrics.jsonl"
        self._tb = None
        if enabled:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "a")
            # lazy: optional; with torch it costs ~4 s (measured) and the CLI imports this module (runs.plots)
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(log_dir=str(Path(run_dir) / "tensorboard"))
            except ImportError:  # tensorboard is optional for the JSONL log
                self._tb = None

    def write(self, step: int, values: dict[str, float], prefix: str = "train", extra: dict | None = None) -> None:
        """One row: scalar `values` (also to TensorBoard) plus JSON-able `extra` fields (JSONL only)."""
        if not self.enabled:
            return
        row = {"step": step, "time": round(time.time(), 3), "split": prefix}
        row.update({k: (float(v) if math.isfinite(float(v)) else str(v)) for k, v in values.items()})
        row.update(extra or {})
        self._file.write(json.dumps(row) + "\n")
        self._file.flush()
        if self._tb is not None:
            for k, v in values.items():
                self._tb.add_scalar(f"{prefix}/{k}", float(v), step)

    def close(self) -> None:
        if self.enabled:
            self._file.close()
            if self._tb is not None:
                self._tb.close()


def read_metrics(run_dir: Path, split: str | None = None) -> list[dict]:
    """The rows of a run's metrics.jsonl (of one split, or all), in file order; [] before the first. A
    line cut short by a kill is skipped."""
    try:
        text = (Path(run_dir) / "metrics.jsonl").read_text()
    except OSError:
        return []
    rows = []
    for line in text.splitlines():
        try:
            rows.append(json.loads(line))
        except ValueError:
            continue
    return [r for r in rows if split is None or r.get("split") == split]
