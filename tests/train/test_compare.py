"""`mvd compare`: paired differences of two agents' returns on the same evaluation seeds."""

import json
import math

import numpy as np
import pytest
from conftest import one_line_error

from mvd_pipeline.errors import UserError
from mvd_pipeline.stages.compare import compare
from mvd_pipeline.stages.evaluate import EVAL_SEED, EvalResult


def write_summary(path, returns, **fields):
    """A summary as `mvd eval` writes it (its own dataclass), with `fields` overriding the result's."""
    result = EvalResult(
        task="reacher_blind", checkpoint="run/checkpoints/step-000000100", step=100, method="mvdreamingv2",
        views=["blind_right", "blind_left"], present=["blind_right", "blind_left"], returns=list(returns),
        action_repeat=2,
    ).to_dict()  # fmt: skip
    result.update(fields)
    path.write_text(json.dumps({"task": result["task"], "results": [result], "baselines": {}}))
    return path


def test_paired_difference_and_its_standard_error(tmp_path):
    a = write_summary(tmp_path / "a.json", [10.0, 20.0, 30.0, 40.0])
    b = write_summary(tmp_path / "b.json", [8.0, 20.0, 25.0, 45.0])
    (_, _, paired), = compare([a], [b]).pairs  # fmt: skip
    d = np.array([2.0, 0.0, 5.0, -5.0])
    assert paired.difference == pytest.approx(0.5)
    assert paired.standard_error == pytest.approx(d.std(ddof=1) / 2.0)
    assert (paired.a_higher, paired.b_higher, paired.episodes) == (2, 1, 4)


def test_pairs_pool_their_episodes_not_their_means(tmp_path):
    """Two training seeds: the pooled difference is over all 2 x n episodes, with their spread."""
    a0 = write_summary(tmp_path / "a0.json", [1.0, 3.0])
    b0 = write_summary(tmp_path / "b0.json", [0.0, 0.0])
    a1 = write_summary(tmp_path / "a1.json", [10.0, 10.0])
    b1 = write_summary(tmp_path / "b1.json", [4.0, 2.0])
    comparison = compare([a0, a1], [b0, b1])
    d = np.array([1.0, 3.0, 6.0, 8.0])
    assert [p.difference for _, _, p in comparison.pairs] == [2.0, 7.0]
    assert comparison.pooled.difference == pytest.approx(4.5)
    assert comparison.pooled.standard_error == pytest.approx(d.std(ddof=1) / math.sqrt(4))
    assert "all 2 pairs: A 6.0, B 1.5; A - B +4.5" in comparison.lines()[-2]


def test_pairs_as_samples_count_the_spread_between_runs(tmp_path):
    """Each run's episodes agree, the runs do not: the episodes' error is small, the runs' is not."""
    runs = [(tmp_path / f"a{k}.json", tmp_path / f"b{k}.json") for k in range(3)]
    for (a, b), shift in zip(runs, (30.0, -10.0, 10.0)):
        write_summary(a, [shift + 1.0, shift, shift - 1.0, shift])
        write_summary(b, [0.0, 0.0, 0.0, 0.0])
    comparison = compare([a for a, _ in runs], [b for _, b in runs])
    over_pairs, means = comparison.over_pairs, np.array([30.0, -10.0, 10.0])
    assert over_pairs.difference == pytest.approx(10.0) == comparison.pooled.difference
    assert over_pairs.standard_error == pytest.approx(means.std(ddof=1) / math.sqrt(3))
    assert over_pairs.standard_error > 2 * comparison.pooled.standard_error
    assert (over_pairs.episodes, over_pairs.a_higher, over_pairs.b_higher) == (3, 2, 1)
    assert comparison.lines()[-1] == (
        "  over the pairs as samples: +10.0, standard error 11.5 over 3 pairs (A higher on 2, B on 1)"
    )
    one = compare([runs[0][0]], [runs[0][1]])
    assert one.over_pairs.standard_error is None and len(one.lines()) == 3


def test_one_episode_has_no_standard_error(tmp_path):
    a = write_summary(tmp_path / "a.json", [5.0])
    b = write_summary(tmp_path / "b.json", [1.0])
    assert compare([a], [b]).pooled.standard_error is None


def test_summaries_of_different_episodes_are_refused(tmp_path):
    a = write_summary(tmp_path / "a.json", [1.0, 2.0])
    with pytest.raises(UserError, match="the same --episodes"):
        compare([a], [write_summary(tmp_path / "b.json", [1.0, 2.0, 3.0])])
    for key, value in [("task", "pendulum_dual"), ("seed", EVAL_SEED + 7), ("episode_steps", 50), ("action_repeat", 4)]:
        other = write_summary(tmp_path / f"b_{key}.json", [1.0, 2.0], **{key: value})
        with pytest.raises(UserError, match=f"not played on the same episodes \\({key}"):
            compare([a], [other])


def test_summaries_without_the_seed_fields_pair_as_played(tmp_path):
    """Summaries from before `seed` / `episode_steps` were recorded were played from EVAL_SEED, uncapped."""
    a = write_summary(tmp_path / "a.json", [3.0, 4.0])
    old = json.loads(a.read_text())
    for key in ("seed", "episode_steps"):
        del old["results"][0][key]
    (tmp_path / "old.json").write_text(json.dumps(old))
    b = write_summary(tmp_path / "b.json", [1.0, 1.0])
    assert compare([tmp_path / "old.json"], [b]).pooled.difference == pytest.approx(2.5)


def test_cli_compares_and_writes_json_and_refuses_bad_files(tmp_path, mvd):
    a = write_summary(tmp_path / "a.json", [10.0, 0.0, 30.0])
    b = write_summary(tmp_path / "b.json", [0.0, 0.0, 20.0])
    out = tmp_path / "cmp" / "a-b.json"
    result = mvd("compare", str(a), "--against", str(b), "--json", str(out))
    assert result.returncode == 0, result.stderr
    assert "A - B on the same seeds: +6.7" in result.stdout
    written = json.loads(out.read_text())
    assert written["pooled"]["a_higher"] == 2 and written["over_pairs"]["episodes"] == 1

    (tmp_path / "bad.json").write_text("{not json")
    one_line_error(mvd("compare", str(a), "--against", str(tmp_path / "bad.json")), "bad.json", "not an `mvd eval`")
    missing = tmp_path / "missing.json"
    one_line_error(mvd("compare", str(a), "--against", str(missing)), "missing.json", "does not exist")
    one_line_error(mvd("compare", str(a), str(a), "--against", str(b)), "2 summaries against 1")
