"""`mvd compare`: is one agent better than another on the same evaluation seeds?

Two evaluations from `mvd eval` play episode i on the same seed (`EVAL_SEED + i`: the same target,
the same start), so the per-episode difference removes the part of the spread that the seeds cause.
The answer is the mean paired difference and its standard error (sample std / sqrt(n)); with several
pairs (one per training seed) their differences are pooled, as the A/B tables in `bench/results/` are.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from mvd_pipeline.errors import UserError
from mvd_pipeline.stages.evaluate import EVAL_SEED

# What must agree for episode i of two summaries to be the same episode. Summaries written before
# `seed` and `episode_steps` were recorded were always played from EVAL_SEED, uncapped.
PAIRING_KEYS = {"task": None, "seed": EVAL_SEED, "episode_steps": None, "action_repeat": None}


@dataclass
class Evaluation:
    """The first result of one `mvd eval` summary (the agent with the cameras asked for)."""

    path: str
    method: str
    step: int
    returns: list[float]
    pairing: dict
    mean: float
    std: float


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

    def line(self) -> str:
        se = "n/a" if self.standard_error is None else f"{self.standard_error:.1f}"
        return (
            f"{self.difference:+.1f}, standard error {se} over {self.episodes} episodes "
            f"(A higher on {self.a_higher}, B on {self.b_higher})"
        )


@dataclass
class Comparison:
    pairs: list[tuple[Evaluation, Evaluation, Paired]]
    pooled: Paired

    def lines(self) -> list[str]:
        out = []
        for a, b, paired in self.pairs:
            for side, e in (("A", a), ("B", b)):
                out.append(
                    f"{side} {e.path}: {e.method} step {e.step}, return {e.mean:.1f} +- {e.std:.1f} "
                    f"over {len(e.returns)} episodes"
                )
            out.append(f"  A - B on the same seeds: {paired.line()}")
        if len(self.pairs) > 1:
            a_mean = np.mean([r for a, _, _ in self.pairs for r in a.returns])
            b_mean = np.mean([r for _, b, _ in self.pairs for r in b.returns])
            out.append(f"all {len(self.pairs)} pairs: A {a_mean:.1f}, B {b_mean:.1f}; A - B {self.pooled.line()}")
        return out

    def to_dict(self) -> dict:
        return {
            "pairs": [{"a": asdict(a), "b": asdict(b), "paired": asdict(p)} for a, b, p in self.pairs],
            "pooled": asdict(self.pooled),
        }


def read_evaluation(path: Path) -> Evaluation:
    try:
        summary = json.loads(Path(path).read_text())
        result = summary["results"][0]
        returns = [float(r) for r in result["returns"]]
    except FileNotFoundError:
        raise UserError(f"{path} does not exist; give the JSON that `mvd eval --json` wrote") from None
    except (OSError, ValueError, KeyError, IndexError, TypeError):  # unreadable, not JSON, or not its shape
        raise UserError(
            f"{path} is not an `mvd eval` summary (no results[0].returns); give the JSON it writes"
        ) from None
    if not returns:
        raise UserError(f"{path} holds no episodes; evaluate with --episodes 1 or more")
    pairing = {key: result.get(key, default) for key, default in PAIRING_KEYS.items()}
    method, step = result.get("method", "?"), int(result.get("step", -1))
    return Evaluation(str(path), method, step, returns, pairing, float(np.mean(returns)), float(np.std(returns)))


def _check_paired(a: Evaluation, b: Evaluation) -> None:
    for key in PAIRING_KEYS:
        if a.pairing[key] != b.pairing[key]:
            raise UserError(
                f"{a.path} and {b.path} were not played on the same episodes ({key} {a.pairing[key]!r} against "
                f"{b.pairing[key]!r}); evaluate both with the same task and settings"
            )
    if len(a.returns) != len(b.returns):
        raise UserError(
            f"{a.path} has {len(a.returns)} episodes and {b.path} {len(b.returns)}; "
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
        d = np.asarray(a.returns) - np.asarray(b.returns)
        pairs.append((a, b, Paired.of(d)))
        differences.append(d)
    return Comparison(pairs, Paired.of(np.concatenate(differences)))
