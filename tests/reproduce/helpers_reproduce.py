"""A fake stage runner for orchestrator tests: writes what each real stage leaves behind, instantly."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np

from mvd_pipeline.stages.reproduce.layout import RunPaths


def fake_score(cell: str, seed: int) -> float:
    return float(sum(map(ord, cell)) % 97 * 10 + seed)


class FakeRunner:
    """Records calls; `fail` = {(cell, stage): returncode}; `interrupt` = (cell, stage): set the stop
    event and return 130 there, as a Ctrl-C would."""

    def __init__(self, fail: dict | None = None, interrupt: tuple[str, str] | None = None):
        self.calls: list[tuple[str, int, str, list[str]]] = []
        self.fail = dict(fail or {})
        self.interrupt = interrupt
        self.lock = threading.Lock()

    def __call__(
        self, stage: str, argv: list[str], log: Path, env: dict, stop: threading.Event, paths: RunPaths
    ) -> int:
        with self.lock:
            self.calls.append((paths.cell, paths.seed, stage, list(argv)))
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "a") as f:
            f.write(f"$ mvd {' '.join(argv)}\n")
            if (paths.cell, stage) in self.fail:
                f.write("Traceback (most recent call last):\nRuntimeError: boom in " + stage + "\n")
                return self.fail[(paths.cell, stage)]
        if self.interrupt == (paths.cell, stage):
            stop.set()
            return 130
        score = fake_score(paths.cell, paths.seed)
        if stage == "collect":
            paths.dataset.mkdir(parents=True, exist_ok=True)
        elif stage == "pretrain":
            import cv2

            (paths.pretrain / "pictures").mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(paths.pretrain / "pictures" / "step-000000010.png"), np.full((40, 80, 3), 128, np.uint8))
        elif stage == "finetune":
            paths.finetune.mkdir(parents=True, exist_ok=True)
            rows = [{"step": s, "split": "eval", "return": score * s / 90} for s in (30, 60, 90)]
            with open(paths.finetune / "metrics.jsonl", "a") as f:
                f.writelines(json.dumps(r) + "\n" for r in rows)
        elif stage == "eval":
            out = Path(argv[argv.index("--json") + 1])
            out.write_text(
                json.dumps(
                    {
                        "task": "t",
                        "results": [{"mean": score, "std": 1.0, "returns": [score - 1, score + 1], "method": "m"}],
                    }
                )
            )
        return 0

    def stages_run(self, cell: str | None = None) -> list[tuple[str, int, str]]:
        return [(c, s, st) for c, s, st, _ in self.calls if cell is None or c == cell]
