"""Trained runs on the Hub (`mvd push RUN`, `USER/NAME[@revision]` wherever a run is taken), to the network
boundary: huggingface_hub's upload is faked at `HfApi`, and its download is either faked at
`snapshot_download` or served for real, offline, from a hand-made Hugging Face cache holding the folder
`mvd push --dry-run` wrote (what another machine's cache holds after a download)."""

import json
import os
import shutil
from pathlib import Path

import httpx
import pytest
import torch
from conftest import one_line_error
from safetensors.torch import load_file, save_file
from typer.testing import CliRunner

from mvd_pipeline.cli import app
from mvd_pipeline.errors import UserError
from mvd_pipeline.runs import hub
from mvd_pipeline.runs.checkpoint import latest_checkpoint, load_checkpoint, stored_recipe

pytestmark = pytest.mark.slow  # out of make test-fast: a run is trained, pushed, fetched and evaluated

TASK, STEPS, SIZE = "pendulum_dual", 12, 32
REPO = "alice/pend-mvd"
COMMIT = "0123456789abcdef0123456789abcdef01234567"
FILES = ["README.md", "config.json", "curves.png", "model.safetensors", "state.json"]


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> tuple[Path, Path]:
    """A tiny pretrained run with what a card reads: an eval summary, a probe summary and its curves."""
    from mvd_pipeline.config import load_recipe
    from mvd_pipeline.runs.plots import plot_run
    from mvd_pipeline.stages.collect import CollectConfig, collect
    from mvd_pipeline.stages.evaluate import evaluate_study
    from mvd_pipeline.stages.pretrain import pretrain
    from mvd_pipeline.stages.probe import probe_run

    root = tmp_path_factory.mktemp("model-hub")
    config = CollectConfig(TASK, 3, "alice/pend", root, episode_steps=STEPS, video=False, size=SIZE)
    dataset = collect(config, show_progress=False).path
    recipe = load_recipe("smoke", ["train.steps=3", "train.device='cpu'", "train.seq_len=8", "train.log_every=1"])
    pretrain(dataset, recipe, root / "run", show_progress=False, command="mvd pretrain --dataset alice/pend --steps 3")
    evaluate_study(root / "run", TASK, 2, episode_steps=STEPS, baselines=["random"])
    probe_run(root / "run", dataset, show_progress=False)
    plot_run(root / "run")
    return dataset, root / "run"


@pytest.fixture(scope="module")
def dry(run, tmp_path_factory) -> Path:
    target = tmp_path_factory.mktemp("dry") / "alice-pend-mvd"
    hub.push_model(run[1], REPO, dry_run=target)
    return target


def _cache(root: Path, folder: Path, repo_id: str = REPO) -> Path:
    """A Hugging Face hub cache as a download leaves it: models--USER--NAME/{refs/main, snapshots/COMMIT/}."""
    storage = root / f"models--{repo_id.replace('/', '--')}"
    shutil.copytree(folder, storage / "snapshots" / COMMIT)
    (storage / "refs").mkdir()
    (storage / "refs" / "main").write_text(COMMIT)
    return root


@pytest.fixture
def hub_cache(dry, tmp_path, monkeypatch) -> Path:
    """`dry` in huggingface_hub's own cache, offline (HF_HUB_OFFLINE=1 in the tests); the cwd is tmp_path."""
    from huggingface_hub import constants

    cache = _cache(tmp_path / "hf-cache", dry)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.chdir(tmp_path)
    return cache


def _online(monkeypatch, token: str | None = "hf_test"):
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", False)
    monkeypatch.setattr("huggingface_hub.get_token", lambda: token)


def _cli(*args: str):
    return CliRunner().invoke(app, list(args))


def _one_line(result, *needles: str) -> str:
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    lines = [line for line in result.stderr.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# ---- the folder and the card ------------------------------------------------------------------------------


def test_dry_run_writes_exactly_one_checkpoint_a_config_and_a_card(run, dry):
    dataset, run_dir = run
    assert sorted(os.listdir(dry)) == FILES
    assert not [p for p in dry.parent.iterdir() if p.name.startswith(".")]  # no staging folder left
    newest = latest_checkpoint(run_dir)
    assert (dry / "model.safetensors").read_bytes() == (newest / "model.safetensors").read_bytes()
    state = json.loads((dry / "state.json").read_text())
    assert state["optimizers"] == {} and state["dataset"]["repo_id"] == "alice/pend"
    assert "path" not in state["dataset"]
    for name in ("state.json", "config.json", "README.md"):  # no machine path travels
        assert str(dataset.parent.parent) not in (dry / name).read_text(), name
    config = json.loads((dry / "config.json").read_text())
    assert config["format"] == hub.MODEL_FORMAT and config["method"] == "mvdreamingv2"
    assert (config["views"], config["image_size"], config["action_dim"]) == (["above", "beside"], SIZE, 1)
    assert config["recipe"] == load_checkpoint(newest).state["recipe"] and config["optimizer_state"] is False
    # the folder is a checkpoint that the one loader reads as it is, weights for weights
    loaded, own = load_checkpoint(dry), load_checkpoint(run_dir)
    assert loaded.training == {} and loaded.step == own.step == 3
    assert loaded.model.keys() == own.model.keys()
    assert all(torch.equal(loaded.model[k], own.model[k]) for k in own.model)


def test_the_card_shows_the_runs_own_tables(run, dry):
    from huggingface_hub import ModelCard

    _, run_dir = run
    card = (dry / "README.md").read_text()
    metadata = ModelCard.load(dry / "README.md").data.to_dict()  # the Hub's own parser reads the front matter
    assert metadata["library_name"] == "mvd-pipeline" and metadata["license"] == "apache-2.0"
    assert "mvd-pipeline" in metadata["tags"] and metadata["datasets"] == ["alice/pend"]
    summary = json.loads(next((run_dir / "eval").glob("*.json")).read_text())
    for r in summary["results"]:
        row = (
            f"| {r['method']} | {', '.join(r['present'])} | {r['mean']:.1f} +- {r['std']:.1f} | {r['episodes']} "
            f"| {r['probe_r2']['mean']:.3f} |"
        )
        assert row in card, row
    random = summary["baselines"]["random"]
    assert f"| random | above, beside | {random['mean']:.1f} +- {random['std']:.1f} | 2 | |" in card
    probe = json.loads(next((run_dir / "probe").glob("*.json")).read_text())
    groups = [g["name"] for g in probe["groups"]]
    for r in probe["subsets"]:
        row = f"| {r['subset']} | " + " | ".join(f"{v:.3f}" for v in [r["r2"][g] for g in groups] + [r["mean"]])
        assert row + " |" in card, row
    for needle in (
        "Multi-View Dreaming",
        "Kinose et al.",
        "`alice/pend`",
        "3 updates, no environment steps",
        "`step-000000003`",
        "![learning curves](curves.png)",
        "mvd pretrain --dataset alice/pend --steps 3",
        f"mvd eval {REPO} --task {TASK}",
        "apache-2.0",
    ):
        assert needle in card, needle
    assert "Not measured" not in card and "http" not in card


def test_a_run_without_measurements_says_so_and_the_options(run, tmp_path):
    _, run_dir = run
    bare = tmp_path / "bare"
    shutil.copytree(run_dir / "checkpoints", bare / "checkpoints")
    hub.push_model(bare, REPO, dry_run=tmp_path / "out", with_optimizer=True, checkpoint="step-3")
    assert sorted(os.listdir(tmp_path / "out")) == ["README.md", "config.json", "model.safetensors", "state.json"] + [
        "training.safetensors"
    ]
    card = (tmp_path / "out" / "README.md").read_text()
    assert card.count("Not measured") == 2 and "Not drawn" in card and "![learning curves]" not in card
    assert json.loads((tmp_path / "out" / "config.json").read_text())["optimizer_state"] is True
    assert "rng/torch" in load_checkpoint(tmp_path / "out").training


def test_push_uploads_that_folder_through_huggingface_hub(run, dry, monkeypatch):
    _online(monkeypatch)
    calls = {}

    class FakeApi:
        def __init__(self, **kw):
            calls["api"] = kw

        def create_repo(self, **kw):
            calls["create_repo"] = kw

        def upload_folder(self, **kw):
            calls["upload_folder"] = kw
            calls["files"] = _tree(Path(kw["folder_path"]))

    monkeypatch.setattr("huggingface_hub.HfApi", FakeApi)
    result = _cli("push", str(run[1]), "--repo-id", REPO, "--private")
    assert result.exit_code == 0, result.output
    assert result.stdout.strip() == f"https://huggingface.co/{REPO}"
    assert calls["api"]["token"] == "hf_test"
    assert calls["create_repo"] == {"repo_id": REPO, "repo_type": "model", "private": True, "exist_ok": True}
    upload = calls["upload_folder"]
    assert upload["repo_id"] == REPO and upload["repo_type"] == "model" and upload["delete_patterns"] == "*"
    assert calls["files"] == _tree(dry)  # byte for byte the dry run's folder, and nothing else
    assert not Path(upload["folder_path"]).exists()  # the staging folder is gone


# ---- the round trip: push -> another machine's cache -> the same returns ---------------------------------


def test_eval_of_the_hub_model_gives_the_runs_returns_on_the_same_seeds(run, dry, hub_cache, tmp_path):
    from mvd_pipeline.stages.evaluate import evaluate_study

    snapshot = hub_cache / "models--alice--pend-mvd" / "snapshots" / COMMIT
    before = _tree(snapshot)
    assert hub.resolve_run(REPO) == hub.resolve_run(f"{REPO}@main") == hub.resolve_run(f"{REPO}@{COMMIT}") == snapshot
    local = evaluate_study(run[1], TASK, 2, episode_steps=STEPS, json_out=tmp_path / "local.json")
    remote = evaluate_study(REPO, TASK, 2, episode_steps=STEPS, drop_each_view=True)
    assert remote.path == Path("runs/hub/alice/pend-mvd/eval/pendulum_dual-all.json") and remote.path.is_file()
    assert remote.results[0].returns == local.results[0].returns
    assert remote.results[0].probe_r2 == local.results[0].probe_r2  # every posterior sample the same
    assert _tree(snapshot) == before  # nothing written into the cache


def test_the_cli_round_trip_in_fresh_processes(run, dry, tmp_path, mvd):
    cache = _cache(tmp_path / "hf-cache", dry)
    args = ["--task", TASK, "--episodes", "2", "--episode-steps", str(STEPS)]
    local = mvd("eval", str(run[1]), *args, "--json", str(tmp_path / "local.json"), cwd=tmp_path)
    remote = mvd("eval", REPO, *args, cwd=tmp_path, env={"HF_HUB_CACHE": str(cache)})
    assert local.returncode == 0 and remote.returncode == 0, remote.stderr
    mine = json.loads((tmp_path / "local.json").read_text())["results"][0]
    theirs = json.loads((tmp_path / "runs/hub/alice/pend-mvd/eval/pendulum_dual-all.json").read_text())["results"][0]
    assert (theirs["returns"], theirs["probe_r2"]) == (mine["returns"], mine["probe_r2"])


def test_probe_collect_and_finetune_take_the_hub_model(run, hub_cache, tmp_path):
    from mvd_pipeline.stages.collect import CollectConfig, collect
    from mvd_pipeline.stages.probe import probe_run

    dataset, run_dir = run
    assert stored_recipe(REPO, hub=True) == stored_recipe(run_dir)
    report = probe_run(REPO, dataset, show_progress=False)
    assert report.json_path == Path("runs/hub/alice/pend-mvd/probe/pend.json") and report.json_path.is_file()
    config = CollectConfig(
        TASK, 1, "bob/from-hub", tmp_path / "ds", policy=REPO, episode_steps=6, video=False, size=SIZE
    )
    assert collect(config, show_progress=False).total_episodes == 1
    copy = tmp_path / "ft-data" / "alice" / "pend"
    shutil.copytree(dataset, copy)
    args = ["finetune", "--from", REPO, "--task", TASK, "--dataset", str(copy), "--out", str(tmp_path / "ft")]
    result = _cli(*args, "--env-steps", str(STEPS), "--episode-steps", str(STEPS), "--device", "cpu", "--quiet")
    assert result.exit_code == 0, (result.output, result.exception)
    state = load_checkpoint(tmp_path / "ft").state
    assert state["commands"][0] == "mvd pretrain --dataset alice/pend --steps 3" and len(state["commands"]) == 2


# ---- every error: one line, exit 2, nothing written, no simulator started -----------------------------------


def _response(status: int) -> httpx.Response:
    return httpx.Response(status, request=httpx.Request("GET", f"https://huggingface.co/api/models/{REPO}"))


def _raising(error: Exception):
    def download(*args, **kwargs):
        raise error

    return download


@pytest.fixture
def no_simulator(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("a simulator was started")

    monkeypatch.setattr("mvd_pipeline.stages.evaluate.make_env", refuse)


def _errors():
    from huggingface_hub.errors import LocalEntryNotFoundError, RepositoryNotFoundError, RevisionNotFoundError

    return {
        "missing repo": (
            REPO,
            _raising(RepositoryNotFoundError("404", response=_response(404))),
            ["no model repository"],
        ),
        "missing revision": (
            f"{REPO}@v9",
            _raising(RevisionNotFoundError("404", response=_response(404))),
            ["no revision 'v9'"],
        ),
        "unreachable": (REPO, _raising(LocalEntryNotFoundError("connection")), ["cannot be reached"]),
        "offline, not cached": ("alice/elsewhere", None, ["not in the local Hugging Face cache", "HF_HUB_OFFLINE=1"]),
    }


@pytest.mark.parametrize("case", ["missing repo", "missing revision", "unreachable", "offline, not cached"])
def test_a_model_that_cannot_be_had_is_one_line(case, tmp_path, monkeypatch, no_simulator):
    from huggingface_hub import constants

    spec, download, needles = _errors()[case]
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "empty-cache"))
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", download is None)  # the real download, offline
    if download is not None:  # huggingface_hub's answers online
        monkeypatch.setattr("huggingface_hub.snapshot_download", download)
    _one_line(_cli("eval", spec, "--task", TASK), *needles)
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no runs/hub/..., no cache entry


def test_a_repo_that_is_not_an_mvd_model_or_is_damaged_is_one_line(dry, tmp_path, monkeypatch, no_simulator):
    monkeypatch.chdir(tmp_path)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "config.json").write_text(json.dumps({"model_type": "bert"}))
    empty = tmp_path / "empty"
    empty.mkdir()
    damaged = tmp_path / "damaged"
    shutil.copytree(dry, damaged)
    weights = load_file(damaged / "model.safetensors")
    name = sorted(weights)[0]
    weights[name] = torch.zeros(3, 3)
    save_file(weights, damaged / "model.safetensors")
    for folder, needles in (
        (foreign, ["is not an mvd model", "format None"]),
        (empty, ["is not an mvd model", "no config.json"]),
        (damaged, ["weights do not fit", name]),
    ):
        monkeypatch.setattr("huggingface_hub.snapshot_download", lambda *a, _f=folder, **kw: str(_f))
        _one_line(_cli("eval", REPO, "--task", TASK), *needles)
        _one_line(_cli("probe", REPO, "--dataset", str(tmp_path / "nowhere")), *needles)
    assert not (tmp_path / "runs").exists()


def test_a_model_whose_cameras_the_task_lacks_is_one_line(hub_cache, tmp_path, no_simulator):
    _one_line(_cli("eval", REPO, "--task", "reacher_blind"), "task 'reacher_blind' has no camera 'above'")
    root = tmp_path / "datasets"
    _one_line(_cli("collect", "lift_single", "--policy", REPO, "--root", str(root)), "cameras above, beside")
    args = ["--task", "reacher_blind", "--dataset", str(tmp_path / "d" / "x"), "--out", str(tmp_path / "ft")]
    _one_line(_cli("finetune", "--from", REPO, *args, "--quiet"), "no camera 'above'")
    assert not root.exists() and not (tmp_path / "runs").exists() and not (tmp_path / "ft").exists()


def test_push_errors_are_one_line_and_leave_nothing(run, tmp_path, monkeypatch):
    import tempfile

    dataset, run_dir = run
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    occupied = tmp_path / "occupied"
    occupied.mkdir()
    (occupied / "mine.txt").write_text("keep")
    neither = tmp_path / "neither"
    neither.mkdir()
    push = ["push", str(run_dir), "--repo-id", REPO]
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_OFFLINE", True)
    _one_line(_cli(*push), "offline", "HF_HUB_OFFLINE")
    _one_line(_cli("push", str(run_dir), "--repo-id", "no-slash"), "USER/NAME")
    _one_line(_cli("push", str(neither), "--repo-id", REPO), "neither an mvd run", "LeRobot dataset")
    _one_line(_cli(*push, "--checkpoint", "step-9", "--dry-run", str(tmp_path / "d")), "no checkpoint at step 9")
    _one_line(_cli(*push, "--dry-run", str(occupied)), "not an empty folder")
    _one_line(_cli("push", str(dataset), "--repo-id", "alice/pend", "--dry-run", str(tmp_path / "d")), "--dry-run")
    _online(monkeypatch, token=None)
    _one_line(_cli(*push), "no Hugging Face token", "hf auth login")
    _online(monkeypatch)

    class DownApi:
        def __init__(self, **kw):
            pass

        def create_repo(self, **kw):
            raise httpx.ConnectError("[Errno -3] Temporary failure in name resolution")

    monkeypatch.setattr("huggingface_hub.HfApi", DownApi)
    _one_line(_cli(*push), "cannot push alice/pend-mvd", "ConnectError")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["neither", "occupied", "tmp"]
    assert [p.name for p in occupied.iterdir()] == ["mine.txt"] and not any((tmp_path / "tmp").iterdir())


def test_the_cli_error_is_one_line_in_a_fresh_process(tmp_path, mvd):
    result = mvd("eval", "alice/elsewhere", "--task", TASK, cwd=tmp_path, env={"HF_HUB_CACHE": str(tmp_path / "c")})
    one_line_error(result, "alice/elsewhere", "HF_HUB_OFFLINE=1")
    assert not any(tmp_path.iterdir())


def test_a_spec_that_is_neither_a_folder_nor_a_repo_id(tmp_path):
    with pytest.raises(UserError, match="not an mvd checkpoint or run"):
        hub.resolve_run(str(tmp_path / "nothing"))
    assert hub.parse_model_spec("alice/m@") is None and hub.parse_model_spec("a/b/c") is None
    assert hub.parse_model_spec("alice/m@refs/pr/1") == ("alice/m", "refs/pr/1")
