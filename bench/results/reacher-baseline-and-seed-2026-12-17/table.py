"""Print this folder's table: return over the bench's 10 seeds after pretraining and after finetuning,
the 30-seed return where eval30.sh ran, and the finetuned probe (common probe set) per camera subset.

usage: python table.py   (mvdreamingv2 seed 0 is read from ../reacher-long-pretrain-2026-12-17/)
"""

import json
from pathlib import Path

here = Path(__file__).parent
long = here.parent / "reacher-long-pretrain-2026-12-17"


def run_files(run):
    """pipeline.sh's files here for a run, e.g. "dreamingv2-seed0": pretrain eval, finetune eval, finetune probe."""
    return tuple(here / f"{run}_{s}.json" for s in ("pretrain_eval", "finetune_eval", "finetune_probe"))


rows = {
    "mvdreamingv2 seed 0": (
        long / "eval-step-000004000.json",
        long / "finetune_eval.json",
        long / "finetune_probe.json",
    ),
    "mvdreamingv2 seed 1": run_files("mvdreamingv2-seed1"),
    "dreamingv2 seed 0": run_files("dreamingv2-seed0"),
    "dreamingv2 seed 1": run_files("dreamingv2-seed1"),
}


def eval30(name):
    """eval30.sh's file for a row: "mvdreamingv2 seed 1" -> eval30_mvdreamingv2-seed1.json."""
    return here / f"eval30_{name.replace(' seed ', '-seed')}.json"


def ret(path):
    if not path.exists():
        return "not run"
    r = json.loads(path.read_text())["results"][0]
    return f"{r['mean']:.1f} +- {r['std']:.1f}"


def probe(path):
    if not path.exists():
        return "not run"
    return " / ".join(f"{s['mean']:.2f}" for s in json.loads(path.read_text())["subsets"])


print(
    "| run | pretrain 4,000, 10 seeds | + finetune 6k env, 10 seeds | + finetune, 30 seeds | probe mean R^2 all / blind_right / blind_left |"
)
print("|---|---|---|---|---|")
for name, (pre, fine, prb) in rows.items():
    print(f"| {name} | {ret(pre)} | {ret(fine)} | {ret(eval30(name))} | {probe(prb)} |")
base = eval30("mvdreamingv2 seed 0")
if base.exists():
    b = json.loads(base.read_text())["baselines"]
    print(
        "| random / expert, 30 seeds | "
        + " / ".join(f"{b[k]['mean']:.1f} +- {b[k]['std']:.1f}" for k in ("random", "expert"))
        + " | | | |"
    )
