"""The smoke profile end to end with the real stages on a 2 x 2 subset of Table 1 (two tasks x two
methods), two runs at a time; the orchestrator is killed with SIGKILL halfway, its stages die with
it, and the second start skips what finished and completes the rest."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
CELLS = ["pendulum_dual_mvdreamingv2", "pendulum_dual_dreamer", "reacher_blind_mvdreamingv2", "reacher_blind_dreamer"]


def _reproduce(results: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "mvd_pipeline.stages.reproduce",
        "--profile",
        "smoke",
        "--jobs",
        "2",
        "--results",
        str(results),
        "--no-progress",
        "--cells",
        *CELLS,
    ]


def _processes_mentioning(text: str) -> list[int]:
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            if text in (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"):
                pids.append(int(proc.name))
        except OSError:
            continue
    return pids


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_smoke_profile_on_a_2x2_subset_survives_a_kill(tmp_path):
    results = tmp_path / "results"
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    log = open(tmp_path / "first.log", "w")
    first = subprocess.Popen(
        _reproduce(results), cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL
    )
    runs = results / "smoke" / "runs"
    deadline = time.monotonic() + 240
    while not list(runs.glob("*/seed0/done.json")):
        assert first.poll() is None, (tmp_path / "first.log").read_text()[-3000:]
        assert time.monotonic() < deadline, "no run finished in 240 s"
        time.sleep(0.5)
    first.send_signal(signal.SIGKILL)
    first.wait()
    log.close()
    finished_before = {p.parent.parent.name for p in runs.glob("*/seed0/done.json")}

    # Its stages get SIGINT from the kernel (PR_SET_PDEATHSIG) and exit: no orphan keeps writing.
    deadline = time.monotonic() + 60
    while _processes_mentioning(str(results)):
        assert time.monotonic() < deadline, f"orphan stages still running: {_processes_mentioning(str(results))}"
        time.sleep(0.5)

    start = time.monotonic()
    second = subprocess.run(
        _reproduce(results), cwd=REPO, env=env, capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL
    )
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-3000:]
    assert f"{len(finished_before)} of 4 runs already finished: skipped" in second.stderr
    out = results / "smoke"
    for cell in CELLS:
        done = json.loads((out / "runs" / cell / "seed0" / "done.json").read_text())
        assert len(done["returns"]) == 2 and all(isinstance(r, float) for r in done["returns"])
    for cell in finished_before:  # not run again: its stages' logs hold one command each
        assert (out / "runs" / cell / "seed0" / "logs" / "eval.log").read_text().count("$ mvd eval") == 1

    md = (out / "table1.md").read_text()
    for row in ("| Reacher (multi-view) | ours |", "| Pendulum (multi-view) | ours |"):
        cols = [c.strip() for c in next(line for line in md.splitlines() if line.startswith(row)).split("|")[3:-1]]
        assert "±" in cols[1] and "±" in cols[2] and cols[0] == "not run"  # MVDreamingV2, Dreamer ran
    assert "936.1 ± 95.9" in md and (out / "table1.tex").read_text().count(r"\pm") >= 22 + 4
    summary = json.loads((out / "summary.json").read_text())
    assert {summary["cells"][c]["status"] for c in CELLS} == {"done"} and summary["failed"] == []
    assert summary["cells"]["pendulum_dual_dreamer"]["curve"]["steps"] == [30, 60, 90]
    for name in (
        "curves_pendulum_dual.png",
        "curves_reacher_blind.png",
        "reconstruction_pendulum_dual.png",
        "reconstruction_reacher_blind.png",
    ):
        assert (out / name).stat().st_size > 5000, name
    print(f"second start: {time.monotonic() - start:.0f} s")
