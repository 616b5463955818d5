"""Where a run of the reproduction keeps its files, and atomic writes.

results/<profile>/
  runs/<cell>/seed<k>/           one run = one cell x one seed
    recipe.toml                  the resolved stage recipe every stage gets (--recipe)
    run.json                     cell, seed, digest of the recipe (a changed recipe -> a fresh run)
    data/local/<cell>-s<k>/      its LeRobot dataset: the random prefill, then finetune's episodes
    pretrain/  finetune/         the stages' run folders (checkpoints, metrics.jsonl, pictures/)
    eval.json                    `mvd eval`'s summary (the final score)
    logs/<stage>.log             each stage's stdout and stderr
    stages/<stage>.done          a stage finished (JSON: seconds, command)
    failed.json                  the last failure: stage, exit code, log tail (removed on retry)
    done.json                    written atomically after eval: the run is finished and skipped
  table1.md  table1.tex  curves_<task>.png  reconstruction_<task>.png  summary.json
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

STAGES = ("collect", "pretrain", "finetune", "eval")


def read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


@dataclass(frozen=True)
class RunPaths:
    results: Path  # results/<profile>
    cell: str
    seed: int

    @property
    def root(self) -> Path:
        return self.results / "runs" / self.cell / f"seed{self.seed}"

    @property
    def repo_id(self) -> str:
        return f"local/{self.cell}-s{self.seed}"

    @property
    def data_root(self) -> Path:
        return self.root / "data"

    @property
    def dataset(self) -> Path:
        return self.data_root / self.repo_id

    @property
    def recipe(self) -> Path:
        return self.root / "recipe.toml"

    @property
    def meta(self) -> Path:
        return self.root / "run.json"

    @property
    def pretrain(self) -> Path:
        return self.root / "pretrain"

    @property
    def finetune(self) -> Path:
        return self.root / "finetune"

    @property
    def eval_json(self) -> Path:
        return self.root / "eval.json"

    @property
    def done(self) -> Path:
        return self.root / "done.json"

    @property
    def failed(self) -> Path:
        return self.root / "failed.json"

    def log(self, stage: str) -> Path:
        return self.root / "logs" / f"{stage}.log"

    def stage_marker(self, stage: str) -> Path:
        return self.root / "stages" / f"{stage}.done"
