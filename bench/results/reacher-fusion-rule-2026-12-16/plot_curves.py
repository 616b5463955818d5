"""Evaluation returns of the four lanes (3-episode evaluations during training, then the 10-seed
evaluation at the end) against env steps; run from this folder with the project's venv."""

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

HERE = Path(__file__).parent
RANDOM, EXPERT = 21.0, 983.3  # the same 10 evaluation seeds (README, Does it learn?)


def curve(rule: str, stage: str) -> tuple[list[int], list[float]]:
    rows = [json.loads(line) for line in (HERE / f"{rule}_{stage}_metrics.jsonl").read_text().splitlines()]
    points = [(r["step"], r["return"]) for r in rows if r["split"] == "eval" and "return" in r]
    return [p[0] for p in points], [p[1] for p in points]


fig, ax = plt.subplots(figsize=(7, 4))
for rule, colour in (("mean", "tab:blue"), ("product", "tab:red")):
    for stage, style in (("scratch", "s--"), ("finetune", "o-")):
        xs, ys = curve(rule, stage)
        final = json.loads((HERE / f"{rule}_{stage}_eval.json").read_text())["results"][0]["mean"]
        pre = json.loads((HERE / f"{rule}_pretrain_eval.json").read_text())["results"][0]["mean"]
        if stage == "finetune":
            xs, ys = [0, *xs], [pre, *ys]
        ax.plot(
            xs,
            ys,
            style,
            color=colour,
            alpha=0.6,
            label=f"{rule}: {'pretrain 1,300 + finetune' if stage == 'finetune' else 'from scratch'}",
        )
        ax.plot([xs[-1]], [final], "*", color=colour, markersize=14)
ax.axhline(RANDOM, color="grey", linestyle=":", label="random")
ax.axhline(EXPERT, color="grey", linestyle="-.", label="expert")
ax.set_xlabel("online env steps")
ax.set_ylabel("evaluation return (stars: 10 seeds)")
ax.set_title("reacher_blind, mvdreamingv2: categorical fusion rule")
ax.legend(fontsize=7)
fig.tight_layout()
fig.savefig(HERE / "curves.png", dpi=100)
