"""Learning curves from a run's metrics.jsonl (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

from mvd_pipeline.atomic import save_figure_atomic
from mvd_pipeline.errors import UserError
from mvd_pipeline.runs.metrics_log import read_metrics

# What a person looks at first, in this order, when present.
CURVES = (
    ("train", "model_loss"),
    ("train", "nce"),
    ("train", "nce_accuracy"),
    ("train", "image_loss"),
    ("train", "kl"),
    ("train", "reward_loss"),
    ("eval", "cross_view_retrieval"),
    ("eval", "reward_mse"),
    ("train", "actor_loss"),
    ("train", "critic_loss"),
    ("eval", "return"),
    ("train", "episode_return"),
)


def run_labels(runs: list[Path]) -> list[str]:
    """Each run's name, with as many parent folders as it takes to tell the runs apart (two runs' own
    `pretrain/` folders are `a/pretrain` and `b/pretrain`)."""
    parts = [Path(r).resolve().parts for r in runs]
    for depth in range(1, max(len(p) for p in parts) + 1):
        labels = ["/".join(p[-depth:]) for p in parts]
        if len(set(labels)) == len(labels):
            return labels
    return labels


def plot_run(run_dirs: Path | list[Path], out: Path | None = None) -> Path:
    """One panel per curve; with several runs, one line per run in every panel (an A/B at a glance)."""
    # lazy: the CLI imports this module at start-up; matplotlib.pyplot costs ~1.2 s (measured), `mvd --help` ~0.5 s
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [Path(run_dirs)] if isinstance(run_dirs, str | Path) else [Path(r) for r in run_dirs]
    if len(runs) > 1 and out is None:
        raise UserError("several runs are drawn into one figure: pass --out PNG")
    labels = run_labels(runs)
    curves: dict[str, list[tuple[str, list]]] = {}
    for run, label in zip(runs, labels):
        rows = read_metrics(run)
        if not rows:
            raise UserError(f"{run} has no metrics.jsonl rows; pass a run folder written by mvd pretrain/finetune")
        for split, key in CURVES:
            points = [(r["step"], r[key]) for r in rows if r.get("split") == split and isinstance(r.get(key), float)]
            if points:
                curves.setdefault(f"{split}/{key}", []).append((label, points))
    panels = [(title, curves[title]) for title in (f"{s}/{k}" for s, k in CURVES) if title in curves]
    cols = 3
    nrows = max(1, -(-len(panels) // cols))
    fig, axes = plt.subplots(nrows, cols, figsize=(4 * cols, 2.6 * nrows), squeeze=False)
    for ax, (title, lines) in zip(axes.flat, panels):
        for name, points in lines:
            xs, ys = zip(*points)
            ax.plot(xs, ys, lw=1.2, label=name)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("step", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        if len(runs) > 1:
            ax.legend(fontsize=6)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    fig.suptitle(str(runs[0]) if len(runs) == 1 else ", ".join(labels), fontsize=9)
    fig.tight_layout()
    return save_figure_atomic(fig, Path(out) if out else runs[0] / "curves.png")
