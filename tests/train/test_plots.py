"""`mvd plot`: one run's curves, or several runs overlaid for an A/B."""

import json

import matplotlib.image
import pytest
from conftest import run_mvd

from mvd_pipeline.errors import UserError
from mvd_pipeline.runs.plots import plot_run, run_labels


def fake_run(folder, nce_start: float):
    folder.mkdir()
    rows = [{"step": s, "split": "train", "nce": nce_start - s / 100, "nce_accuracy": s / 1000} for s in (25, 50, 75)]
    (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return folder


def test_several_runs_go_into_one_figure(tmp_path):
    a, b = fake_run(tmp_path / "glorot", 6.2), fake_run(tmp_path / "torch", 6.0)
    out = plot_run([a, b], tmp_path / "ab.png")
    assert out == tmp_path / "ab.png" and matplotlib.image.imread(out).shape[0] > 100
    assert not (a / "curves.png").exists()  # the runs' own figures are left alone


def test_runs_of_the_same_name_are_told_apart_by_their_parents(tmp_path):
    runs = [tmp_path / "seed0" / "pretrain", tmp_path / "seed1" / "pretrain", tmp_path / "x" / "finetune"]
    assert run_labels(runs) == ["seed0/pretrain", "seed1/pretrain", "x/finetune"]
    assert run_labels([tmp_path / "glorot", tmp_path / "torch"]) == ["glorot", "torch"]


def test_several_runs_need_an_out_path_and_each_its_metrics(tmp_path):
    a = fake_run(tmp_path / "a", 6.2)
    with pytest.raises(UserError, match="pass --out PNG"):
        plot_run([a, a])
    (tmp_path / "empty").mkdir()
    result = run_mvd("plot", str(a), str(tmp_path / "empty"), "--out", str(tmp_path / "x.png"))
    assert result.returncode != 0 and "has no metrics.jsonl rows" in result.stderr + result.stdout
    assert not (tmp_path / "x.png").exists()
    result = run_mvd("plot", str(a))
    assert result.returncode == 0 and (a / "curves.png").exists()
