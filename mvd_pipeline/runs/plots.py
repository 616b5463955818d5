"""Learning curves from a run's metrics.jsonl (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

from mvd_pipeline.atomic import save_figure_atomic
from mvd_pipeline.errors import UserError
from mvd_pipeline.runs.metrics_log import read_metrics

# What a person looks at first, in this order, when present.
CURVES = (
    ("train", "model_loss"),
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


def plot_run(run_dir: Path, out: Path | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(run_dir)
    if not rows:
        raise UserError(f"{run_dir} has no metrics.jsonl rows; pass a run folder written by mvd pretrain/finetune")
    panels = []
    for split, key in CURVES:
        points = [(r["step"], r[key]) for r in rows if r.get("split") == split and isinstance(r.get(key), float)]
        if points:
            panels.append((f"{split}/{key}", points))
    cols = 3
    nrows = max(1, -(-len(panels) // cols))
    fig, axes = plt.subplots(nrows, cols, figsize=(4 * cols, 2.6 * nrows), squeeze=False)
    for ax, (title, points) in zip(axes.flat, panels):
        xs, ys = zip(*points)
        ax.plot(xs, ys, lw=1.2)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("step", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    fig.suptitle(str(run_dir), fontsize=9)
    fig.tight_layout()
    return save_figure_atomic(fig, Path(out) if out else Path(run_dir) / "curves.png")
