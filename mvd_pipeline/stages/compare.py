"""`mvd compare`: is one agent better than another on the same evaluation seeds?

Two evaluations from `mvd eval` play episode i on the same seed (`EVAL_SEED + i`: the same target,
the same start), so the per-episode difference removes the part of the spread that the seeds cause.
The answer is the mean paired difference and its standard error (sample std / sqrt(n)); with several
pairs (one per training seed) their differences are pooled, as the A/B tables in `bench/results/` are.
That pooled error counts only the evaluation seeds. A run's return also moves with its training seed and
its finetune's own luck (a finetune repeated from the same pretrain moved reacher_blind's 30-seed return
by -82 to +119, bench/results/reacher-data-size-2026-12-25/), so with several pairs the differences of the
pairs' means get their own standard error too: the one to read when runs, not episodes, are the samples.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from mvd_pipeline.errors import UserError
from mvd_pipeline.stages.evaluate import EvalResult

# What must agree for episode i of two summaries to be the same episode. Summaries written before
# `seed` and `episode_steps` were recorded get EvalResult's defaults, which is how they were played.
PAIRING = ("task", "seed", "episode_steps", "action_repeat")


@dataclass
class Evaluation:
    """The first result of one `mvd eval` summary (the agent with the cameras asked for)."""

    path: str
    result: EvalResult


@dataclass
class Paired:
    """Mean of `a - b` over shared episodes, its standard error (None for one episode), and how often
    each side was higher."""

    difference: float
    standard_error: float | None
    episodes: int
    a_higher: int
    b_higher: int

    @classmethod
    def of(cls, differences: np.ndarray) -> Paired:
        n = len(differences)
        se = float(np.std(differences, ddof=1) / math.sqrt(n)) if n > 1 else None
        return cls(float(np.mean(differences)), se, n, int((differences > 0).sum()), int((differences < 0).sum()))

    def line(self, unit: str = "episodes") -> str:
        se = "n/a" if self.standard_error is None else f"{self.standard_error:.1f}"
        return (
            f"{self.difference:+.1f}, standard error {se} over {self.episodes} {unit} "
            f"(A higher on {self.a_higher}, B on {self.b_higher})"
        )


@dataclass
class Comparison:
    pairs: list[tuple[Evaluation, Evaluation, Paired]]
    pooled: Paired

    @property
    def over_pairs(self) -> Paired:
        """The pairs' mean differences as the samples (its `episodes` counts pairs)."""
        return Paired.of(np.array([paired.difference for _, _, paired in self.pairs]))

    def lines(self) -> list[str]:
        out = []
        for a, b, paired in self.pairs:
            for side, e in (("A", a), ("B", b)):
                r = e.result
                out.append(
                    f"{side} {e.path}: {r.method} step {r.step}, return {r.mean:.1f} +- {r.std:.1f} "
                    f"over {len(r.returns)} episodes"
                )
            out.append(f"  A - B on the same seeds: {paired.line()}")
        if len(self.pairs) > 1:
            a_mean = np.mean([r for a, _, _ in self.pairs for r in a.result.returns])
            b_mean = np.mean([r for _, b, _ in self.pairs for r in b.result.returns])
            out.append(f"all {len(self.pairs)} pairs: A {a_mean:.1f}, B {b_mean:.1f}; A - B {self.pooled.line()}")
            out.append(f"  over the pairs as samples: {self.over_pairs.line('pairs')}")
        return out

    def to_dict(self) -> dict:
        return {
            "pairs": [
                {
                    "a": {"path": a.path, **a.result.to_dict()},
                    "b": {"path": b.path, **b.result.to_dict()},
                    "paired": asdict(p),
                }
                for a, b, p in self.pairs
            ],
            "pooled": asdict(self.pooled),
            "over_pairs": asdict(self.over_pairs),
        }


def read_evaluation(path: Path) -> Evaluation:
    names = {f.name for f in fields(EvalResult)}
    try:
        summary = json.loads(Path(path).read_text())
        result = EvalResult(**{k: v for k, v in summary["results"][0].items() if k in names})
        result.returns = [float(r) for r in result.returns]
    except FileNotFoundError:
        raise UserError(f"{path} does not exist; give the JSON that `mvd eval --json` wrote") from None
    # unreadable, not JSON, or not its shape (no results[0], a field missing, a return not a number)
    except (OSError, ValueError, KeyError, IndexError, TypeError, AttributeError):
        raise UserError(
            f"{path} is not an `mvd eval` summary (no results[0] with its returns); give the JSON it writes"
        ) from None
    if not result.returns:
        raise UserError(f"{path} holds no episodes; evaluate with --episodes 1 or more")
    return Evaluation(str(path), result)


def _check_paired(a: Evaluation, b: Evaluation) -> None:
    for key in PAIRING:
        mine, theirs = getattr(a.result, key), getattr(b.result, key)
        if mine != theirs:
            raise UserError(
                f"{a.path} and {b.path} were not played on the same episodes ({key} {mine!r} against "
                f"{theirs!r}); evaluate both with the same task and settings"
            )
    if len(a.result.returns) != len(b.result.returns):
        raise UserError(
            f"{a.path} has {len(a.result.returns)} episodes and {b.path} {len(b.result.returns)}; "
            "evaluate both with the same --episodes"
        )


def compare(a_paths: list[Path], b_paths: list[Path]) -> Comparison:
    """Pair a_paths[i] with b_paths[i] (e.g. one pair per training seed) and pool the differences."""
    if not a_paths or len(a_paths) != len(b_paths):
        raise UserError(
            f"{len(a_paths)} summaries against {len(b_paths)}; give one --against per summary, in the same order"
        )
    pairs, differences = [], []
    for a_path, b_path in zip(a_paths, b_paths):
        a, b = read_evaluation(a_path), read_evaluation(b_path)
        _check_paired(a, b)
        d = np.asarray(a.result.returns) - np.asarray(b.result.returns)
        pairs.append((a, b, Paired.of(d)))
        differences.append(d)
    return Comparison(pairs, Paired.of(np.concatenate(differences)))
