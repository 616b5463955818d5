"""The random and expert figures the docs quote are computed, not typed.

docs/baselines.json holds per-episode returns of the random policy and the scripted expert on the
evaluation seeds (episode i on seed 1 000 000 + i), written by `bench/bench_experts.py --json`. Every
figure quoted under that protocol is the mean +- std (population) of the first N of those returns, N
being the episodes or seeds its table states. The fast tests parse the figures out of the README's
tables and docs/results.md and recompute each from the file, to the printed precision; the slow one
replays episodes with the package's own `baseline_returns` (as `mvd eval --baselines` plays them, at
its 64x64 images) and gets the file's returns, so the file is what the code computes.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from mvd_pipeline.envs import TASKS

REPO = Path(__file__).resolve().parents[1]
BASELINES = json.loads((REPO / "docs" / "baselines.json").read_text())
FIGURE = re.compile(r"(\d+\.\d+) \+- (\d+\.\d+)(?: \((\d+)%\))?")


def episodes_of(task: str) -> dict:
    """The file's entry for `task`: its own, or the one whose physics and seeds it shares."""
    return BASELINES["tasks"][BASELINES["same_episodes"].get(task, task)]


def mean_std(values: list, n: int, mean_like: str, std_like: str) -> tuple[str, str]:
    """mean and population std of the first n values, with as many decimals as the printed figures."""
    prefix = np.asarray(values[:n], float)
    dm, ds = (len(s.split(".")[1]) for s in (mean_like, std_like))
    return f"{prefix.mean():.{dm}f}", f"{prefix.std():.{ds}f}"


def markdown_tables(text: str):
    """(header cells, rows of cells) of every markdown table in `text`."""
    block: list[str] = []
    for line in [*text.splitlines(), ""]:
        if line.startswith("|"):
            block.append(line)
            continue
        if len(block) > 2:
            cells = [[c.strip() for c in row.strip().strip("|").split("|")] for row in block]
            yield cells[0], cells[2:]
        block = []


def readme_quotes() -> list[tuple]:
    """(where, task, policy, n, mean, std, success%) of every random/expert figure in the README's tables."""
    quotes = []
    for header, rows in markdown_tables((REPO / "README.md").read_text()):
        columns = {
            policy: next((i for i, h in enumerate(header) if h.lower().startswith(policy)), None)
            for policy in ("random", "expert")
        }
        if None in columns.values():
            continue
        episodes = next((i for i, h in enumerate(header) if h.lower() == "episodes"), None)
        for row in rows:
            task = row[0].strip("`")
            if episodes is not None:
                n = int(row[episodes])
            else:
                found = re.search(r"(\d+) (?:evaluation )?seeds", " | ".join(row))
                assert found, f"README row {row} quotes random/expert without its number of seeds"
                n = int(found.group(1))
            for policy, column in columns.items():
                figure = FIGURE.match(row[column])
                assert figure, f"README: {task} {policy} cell {row[column]!r} is not 'mean +- std'"
                quotes.append((f"README {header[0]}/{header[column]}", task, policy, n, *figure.groups()))
    return quotes


def results_quotes() -> list[tuple]:
    """docs/results.md: table rows `| random / expert on seeds 0-N | R +- r / E +- e |` and prose
    `random R, expert E on seeds 0-N`, each for the task of the section (### heading) it is in."""
    row = re.compile(r"\| random / expert on seeds 0-(\d+) \| (\d+\.\d) \+- (\d+\.\d) / (\d+\.\d) \+- (\d+\.\d) \|")
    prose = re.compile(r"random (\d+\.\d), expert (\d+\.\d) on seeds 0-(\d+)")
    quotes, task = [], None
    for line in (REPO / "docs" / "results.md").read_text().splitlines():
        if line.startswith("### "):
            task = next((t for t in TASKS if line[4:].startswith(t)), None)
        for m in row.finditer(line):
            assert task, f"results.md: {line!r} is in no task's section"
            n = int(m.group(1)) + 1
            quotes.append(("results.md table", task, "random", n, m.group(2), m.group(3), None))
            quotes.append(("results.md table", task, "expert", n, m.group(4), m.group(5), None))
        for m in prose.finditer(line):
            assert task, f"results.md: {line!r} is in no task's section"
            n = int(m.group(3)) + 1
            quotes.append(("results.md text", task, "random", n, m.group(1), None, None))
            quotes.append(("results.md text", task, "expert", n, m.group(2), None, None))
    return quotes


POLICY_ROWS = {"random": "random", "expert": "expert", "expert + noise 0.3": "noisy_expert"}


def baselines_doc_rows() -> list[tuple[str, str, list[str], list[str]]]:
    """docs/baselines.md's table: (task, policy, seed-range headers, cells) per row; a blank task cell is
    the row above's task."""
    (header, rows), task, out = _baselines_table(), None, []
    for row in rows:
        task = row[0].strip("`") or task
        out.append((task, POLICY_ROWS[row[1]], header[2:-1], row[2:]))
    return out


def _baselines_table():
    tables = [t for t in markdown_tables((REPO / "docs" / "baselines.md").read_text()) if t[0][1] == "policy"]
    assert len(tables) == 1, "docs/baselines.md has one table of the figures"
    return tables[0]


def baselines_doc_quotes() -> list[tuple]:
    quotes = []
    for task, policy, headers, cells in baselines_doc_rows():
        for head, cell in zip(headers, cells[:-1], strict=True):
            n = int(re.fullmatch(r"seeds 0-(\d+)", head).group(1)) + 1
            if cell == "not run":
                assert n > len(episodes_of(task)[policy]["returns"]), (task, policy, head)
                continue
            figure = FIGURE.fullmatch(cell)
            assert figure, f"docs/baselines.md: {task} {policy} {head} {cell!r} is not 'mean +- std'"
            quotes.append(("baselines.md", task, policy, n, *figure.groups()))
    return quotes


QUOTES = readme_quotes() + results_quotes() + baselines_doc_quotes()


def test_every_quote_is_found():
    """The parsers see every quote (a table rewritten into another shape would otherwise go unchecked):
    the README's Tasks table (every task) and Results table (two tasks), results.md's three tables and
    two sentences."""
    readme = [q for q in QUOTES if q[0].startswith("README")]
    assert {q[1] for q in readme} == set(TASKS)
    assert len(readme) == 2 * (len(TASKS) + 2)
    assert len([q for q in QUOTES if q[0] == "results.md table"]) == 2 * 3
    assert len([q for q in QUOTES if q[0] == "results.md text"]) == 2 * 2
    assert len([q for q in QUOTES if q[0] == "baselines.md"]) >= 2 * 3  # random and expert per task at least


@pytest.mark.parametrize("where,task,policy,n,mean,std,success", QUOTES, ids=lambda v: str(v) if v else "")
def test_quoted_figure_is_the_files_prefix(where, task, policy, n, mean, std, success):
    entry = episodes_of(task)
    returns = entry[policy]["returns"]
    assert n <= len(returns), f"{where}: {task} quotes {n} episodes, docs/baselines.json has {len(returns)}"
    got_mean, got_std = mean_std(returns, n, mean, std or mean)
    assert (mean, std or got_std) == (got_mean, got_std), (
        f"{where}: {task} {policy} over {n} episodes is {got_mean} +- {got_std} in docs/baselines.json, "
        f"the doc says {mean} +- {std}"
    )
    if success is not None:
        assert f"{np.mean(entry[policy]['success'][:n]):.0%}" == f"{success}%", (where, task, policy)


def test_baselines_doc_success_and_noise():
    """docs/baselines.md's success column: over all the file's episodes; its noisy rows: the file's sigma."""
    rows = baselines_doc_rows()
    assert {task for task, *_ in rows} == set(BASELINES["tasks"])
    for task, policy, _, cells in rows:
        entry = episodes_of(task)
        assert cells[-1] == f"{np.mean(entry[policy]['success']):.0%}", (task, policy)
        if policy == "noisy_expert":
            assert entry["noise"] == 0.3


def test_file_states_its_protocol():
    assert set(BASELINES["same_episodes"].values()) <= set(BASELINES["tasks"])
    assert set(BASELINES["tasks"]) | set(BASELINES["same_episodes"]) == set(TASKS)
    for task, entry in BASELINES["tasks"].items():
        spec = TASKS[task]
        assert entry["seed_base"] == 1_000_000  # stages/evaluate.py EVAL_SEED (the slow test imports it)
        assert (entry["episode_steps"], entry["action_repeat"]) == (spec.episode_steps, spec.action_repeat)
        for key in ("command", "date", "cpu"):
            assert entry[key], (task, key)
        for policy in ("random", "expert"):
            assert len(entry[policy]["returns"]) == len(entry[policy]["success"]) == entry["episodes"]
    for alias, measured in BASELINES["same_episodes"].items():
        shared = ("simulator", "domain", "action_dim", "action_repeat", "episode_steps", "sim_dt")
        assert [getattr(TASKS[alias], k) for k in shared] == [getattr(TASKS[measured], k) for k in shared]


@pytest.mark.slow  # out of make test-fast: plays six pendulum episodes (about 20 s)
def test_file_is_what_the_code_computes():
    """baseline_returns (mvd eval --baselines; 64x64 images, the file's were 16x16) replays the file's
    first two random and expert episodes of pendulum_dual, random's one rewarded episode among the 30,
    and pendulum_single's first expert episode (the same physics and seeds, other cameras)."""
    from mvd_pipeline.stages.evaluate import EVAL_SEED, baseline_returns

    entry = BASELINES["tasks"]["pendulum_dual"]
    assert entry["seed_base"] == EVAL_SEED
    protocol = dict(seed=EVAL_SEED, episode_steps=entry["episode_steps"], action_repeat=entry["action_repeat"])
    for policy in ("random", "expert"):
        got = baseline_returns("pendulum_dual", policy, 2, **protocol)
        assert got == pytest.approx(entry[policy]["returns"][:2], abs=1e-6), policy
    rewarded = [i for i, r in enumerate(entry["random"]["returns"]) if r > 0]
    if rewarded:  # random's first two earn 0.0: check one that earns something
        i = rewarded[0]
        got = baseline_returns("pendulum_dual", "random", 1, **{**protocol, "seed": EVAL_SEED + i})
        assert got == pytest.approx([entry["random"]["returns"][i]], abs=1e-6)
    got = baseline_returns("pendulum_single", "expert", 1, **protocol)
    assert got == pytest.approx(entry["expert"]["returns"][:1], abs=1e-6)
