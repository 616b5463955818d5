"""The long pretrain's curve: 10-seed return, probe-set R^2 and train NCE per checkpoint, and the finetunes.

usage: curve.py RESULTS_DIR   (holds eval-step-*.json, probe-step-*.json, pretrain_metrics.jsonl and
finetune*_eval.json)
Prints the table and writes curve.png beside them. Random and expert returns on the same 10
evaluation seeds are the bench's (`../reacher-fusion-rule-2026-12-16/`).
"""

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

RANDOM, EXPERT = 21.0, 983.3
folder = Path(sys.argv[1])
rows = []
for path in sorted(folder.glob("eval-step-*.json")):
    result = json.loads(path.read_text())["results"][0]
    probe = json.loads((folder / path.name.replace("eval-", "probe-")).read_text())["subsets"][0]["r2"]
    rows.append((result["step"], result["mean"], result["std"], sum(r > 0 for r in result["returns"]), probe))
train = [json.loads(line) for line in (folder / "pretrain_metrics.jsonl").open()]
train = [m for m in train if m["split"] == "train"]

print(f"{'updates':>7s} {'return':>15s} {'seeds > 0':>9s} {'arm_angles':>10s} {'to_target':>9s} {'velocity':>8s}")
for step, mean, std, scored, r2 in rows:
    print(
        f"{step:7d} {mean:7.1f} +- {std:5.1f} {scored:9d} {r2['arm_angles']:10.2f} {r2['to_target']:9.2f} {r2['velocity']:8.2f}"
    )

fig, (ret, r2ax, nce) = plt.subplots(1, 3, figsize=(13, 3.6))
steps = [r[0] for r in rows]
ret.errorbar(steps, [r[1] for r in rows], yerr=[r[2] for r in rows], marker="o", capsize=3, label="mvdreamingv2")
ret.axhline(RANDOM, color="grey", ls=":", label=f"random {RANDOM:g}")
ret.axhline(EXPERT / 2, color="green", ls="--", label=f"half expert {EXPERT / 2:.0f}")
ret.axhline(RANDOM + 300, color="orange", ls="--", label="random + 300")
# the finetunes (6k env steps from the 4,000- and the 6,000-update checkpoint), at their own update counts
finetunes = [json.loads(p.read_text())["results"][0] for p in sorted(folder.glob("finetune*_eval.json"))]
if finetunes:
    ret.errorbar(
        [r["step"] for r in finetunes],
        [r["mean"] for r in finetunes],
        yerr=[r["std"] for r in finetunes],
        marker="*",
        ms=12,
        capsize=3,
        ls="none",
        label="+ finetune 6k env steps",
    )
for r in finetunes:
    print(f"finetune: {r['step']} updates, {r['mean']:.1f} +- {r['std']:.1f}")
ret.set(title="return, 10 seeds (dots: pretrain only)", xlabel="updates")
ret.legend(fontsize=7)
for group in ("arm_angles", "to_target", "velocity"):
    r2ax.plot(steps, [r[4][group] for r in rows], marker="o", label=group)
r2ax.axhline(0, color="grey", lw=0.5)
r2ax.set(title="probe R^2, 40 new targets (all cameras)", xlabel="updates", ylim=(-0.3, 1.0))
r2ax.legend(fontsize=7)
nce.plot([m["step"] for m in train], [m["nce"] for m in train], lw=0.8)
nce.axhline(6.238, color="grey", ls=":", label="chance log 512")
nce.set(title="train NCE (k = 0)", xlabel="updates")
nce.legend(fontsize=7)
fig.tight_layout()
fig.savefig(folder / "curve.png", dpi=110)
print(f"figure {folder / 'curve.png'}")
