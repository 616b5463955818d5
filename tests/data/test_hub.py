"""`mvd push` / `mvd pull`: everything up to the network call, and one-line errors offline."""

import httpx
import pytest

from mvd_pipeline.data import hub
from mvd_pipeline.data.metadata import spool_dir
from mvd_pipeline.errors import UserError
from mvd_pipeline.stages.collect import CollectConfig, collect

pytestmark = pytest.mark.slow  # out of make test-fast: datasets are collected for the push and pull paths


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("hub")
    result = collect(
        CollectConfig(task="reacher_blind", episodes=2, repo_id="alice/blind", root=root, episode_steps=6, video=False),
        show_progress=False,
    )
    hub.append_provenance(
        result.path,
        {
            "command": "mvd collect reacher_blind --episodes 2",
            "policy": "random",
            "seed": 0,
            "episodes_added": 2,
            "version": "test",
        },
    )
    return root, result.path


def _online(monkeypatch):
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", False)


def test_push_offline_is_one_line(dataset, mvd):
    root, _ = dataset
    result = mvd("push", str(root), "--repo-id", "alice/blind")
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [result.stderr.strip()]
    assert "offline" in result.stderr and "HF_HUB_OFFLINE" in result.stderr


def test_pull_offline_is_one_line_and_writes_nothing(tmp_path, mvd):
    result = mvd("pull", "alice/elsewhere", "--root", str(tmp_path))
    assert result.returncode == 2 and result.stderr.startswith("error: cannot pull alice/elsewhere")
    assert len(result.stderr.strip().splitlines()) == 1
    assert not any(tmp_path.iterdir())


def test_pull_of_a_dataset_already_here_needs_no_network(dataset):
    root, path = dataset
    assert hub.pull_dataset("alice/blind", root) == path


def test_push_without_a_token(dataset, monkeypatch, tmp_path):
    _online(monkeypatch)
    monkeypatch.setattr("huggingface_hub.get_token", lambda: None)
    with pytest.raises(UserError, match="no Hugging Face token"):
        hub.push_dataset(dataset[0], "alice/blind")


def test_push_refuses_unfinished_writes(dataset, tmp_path):
    _, path = dataset
    spool = spool_dir(path)
    spool.mkdir()
    (spool / "ep-000000000.npz").write_bytes(b"")
    try:
        with pytest.raises(UserError, match="unfinished writes"):
            hub.push_dataset(path, "alice/blind")
    finally:
        (spool / "ep-000000000.npz").unlink()
        spool.rmdir()


def test_push_uploads_the_dataset_folder_with_a_card(dataset, monkeypatch):
    _, path = dataset
    _online(monkeypatch)
    monkeypatch.setattr("huggingface_hub.get_token", lambda: "hf_test")
    calls = {}

    class FakeApi:
        def create_repo(self, **kw):
            calls["create_repo"] = kw

        def upload_folder(self, **kw):
            calls["upload_folder"] = kw

        def delete_tag(self, *a, **kw):
            pass

        def create_tag(self, *a, **kw):
            calls["tag"] = kw

    monkeypatch.setattr("lerobot.datasets.lerobot_dataset.HfApi", FakeApi)
    monkeypatch.setattr(
        "huggingface_hub.DatasetCard.push_to_hub", lambda self, **kw: calls.setdefault("card", (str(self), kw))
    )
    url = hub.push_dataset(path, "alice/blind")
    assert url.endswith("/datasets/alice/blind")
    assert calls["create_repo"]["repo_id"] == "alice/blind"
    upload = calls["upload_folder"]
    assert upload["folder_path"] == path and upload["repo_type"] == "dataset"
    assert "meta/**" in upload["allow_patterns"] and "videos/**" in upload["allow_patterns"]
    card, _ = calls["card"]
    for needle in (
        "reacher_blind",
        "blind_right",
        "blind_left",
        "**Episodes:** 2",
        "mvd collect reacher_blind --episodes 2",
        "view:blind_left",
        "Multi-View Dreaming",
    ):
        assert needle in card, needle


def test_push_network_failure_is_one_line(dataset, monkeypatch):
    _, path = dataset
    _online(monkeypatch)
    monkeypatch.setattr("huggingface_hub.get_token", lambda: "hf_test")

    class DownApi:
        def create_repo(self, **kw):
            raise httpx.ConnectError("[Errno -3] Temporary failure in name resolution")

    monkeypatch.setattr("lerobot.datasets.lerobot_dataset.HfApi", DownApi)
    with pytest.raises(UserError) as err:
        hub.push_dataset(path, "alice/blind")
    assert "ConnectError" in str(err.value) and "\n" not in str(err.value)


def test_pull_network_failure_leaves_no_dataset(tmp_path, monkeypatch):
    _online(monkeypatch)

    def down(*a, **kw):
        raise httpx.ConnectError("network unreachable")

    monkeypatch.setattr("lerobot.datasets.dataset_metadata.snapshot_download", down)
    monkeypatch.setattr("lerobot.datasets.dataset_metadata.get_safe_version", lambda repo, rev, **kw: rev)
    with pytest.raises(UserError, match="cannot pull alice/remote"):
        hub.pull_dataset("alice/remote", tmp_path)
    assert not (tmp_path / "alice" / "remote").exists()
