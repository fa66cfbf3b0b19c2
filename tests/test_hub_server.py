"""The fake Hub (tests/hub_server.py) against the real huggingface_hub client: no mocks of the client, so
these also pin down the Hub contract that fm-il's publish / download tests rely on."""

from pathlib import Path

import hub_server
import pytest
from hub_server import GITATTRIBUTES, FakeHub
from huggingface_hub import (
    DatasetCard,
    HfApi,
    constants,
    hf_hub_download,
    snapshot_download,
    upload_file,
)
from huggingface_hub.errors import (
    HfHubHTTPError,
    LocalEntryNotFoundError,
    RemoteEntryNotFoundError,
    RepositoryNotFoundError,
    RevisionNotFoundError,
)
from huggingface_hub.utils import get_session

# The fixture, bound here by assignment: an import would make ruff flag every test parameter as F811.
fake_hub = hub_server.fake_hub
# Made at import, like huggingface_hub.hf_api.api (behind upload_file): the fixture must repoint it.
MODULE_API = HfApi()
BINARY = bytes(range(256)) * 20 + b"\x00\xff\x00"


def _folder(root: Path) -> dict[str, bytes]:
    """A small dataset-like folder: text, JSON, a nested subfolder and a binary file."""
    files = {
        "meta/info.json": b'{"codebase_version": "v3.0"}\n',
        "data/chunk-000/file-000.bin": BINARY,
        "data/chunk-000/deep/notes.txt": "d\u00e9j\u00e0 vu\n".encode(),
        "top.txt": b"top\n",
    }
    for rel, data in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data)
    return files


def _snapshot_files(folder: Path) -> dict[str, bytes]:
    return {
        p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def test_create_repo_model_and_dataset(fake_hub: FakeHub) -> None:
    api = HfApi()
    model = api.create_repo("tiny-policy")  # no namespace: the token's user, as on the Hub
    assert (model.repo_id, model.repo_type, model.endpoint) == (
        "test-user/tiny-policy",
        "model",
        fake_hub.endpoint,
    )
    assert model == f"{fake_hub.endpoint}/test-user/tiny-policy"
    dataset = api.create_repo("fm-il/pick", repo_type="dataset", private=True)
    assert (dataset.repo_id, dataset.repo_type) == ("fm-il/pick", "dataset")
    assert api.create_repo("fm-il/pick", repo_type="dataset", exist_ok=True).repo_id == "fm-il/pick"
    with pytest.raises(HfHubHTTPError) as err:
        api.create_repo("fm-il/pick", repo_type="dataset")
    assert err.value.response.status_code == 409

    info = api.dataset_info("fm-il/pick")
    assert info.private and info.id == "fm-il/pick" and len(info.sha) == 40
    assert [s.rfilename for s in info.siblings] == [".gitattributes"]  # the Hub's initial commit
    assert api.repo_exists("test-user/tiny-policy") and not api.repo_exists(
        "test-user/tiny-policy", repo_type="dataset"
    )
    assert api.whoami()["name"] == "test-user"
    assert fake_hub.repos() == [("dataset", "fm-il/pick"), ("model", "test-user/tiny-policy")]
    # Private repos are invisible without a token; writes need one.
    with pytest.raises(RepositoryNotFoundError):
        HfApi(token=False).dataset_info("fm-il/pick")
    with pytest.raises(HfHubHTTPError) as err:
        HfApi(token=False).create_repo("fm-il/other")
    assert err.value.response.status_code == 401


def test_upload_folder_nested_and_binary(fake_hub: FakeHub, tmp_path: Path) -> None:
    files = _folder(tmp_path / "ds")
    api = HfApi()
    api.create_repo("fm-il/pick", repo_type="dataset")
    info = api.upload_folder(repo_id="fm-il/pick", repo_type="dataset", folder_path=tmp_path / "ds",
                             commit_message="Upload the dataset")  # fmt: skip
    assert info.oid == fake_hub.refs("dataset", "fm-il/pick")["branches"]["main"]
    assert info.repo_url.repo_id == "fm-il/pick" and info.commit_url.endswith(
        f"/datasets/fm-il/pick/commit/{info.oid}"
    )
    assert fake_hub.files("dataset", "fm-il/pick") == {".gitattributes": GITATTRIBUTES, **files}
    assert fake_hub.commits("dataset", "fm-il/pick")[0]["title"] == "Upload the dataset"
    assert sorted(api.list_repo_files("fm-il/pick", repo_type="dataset")) == sorted(
        [".gitattributes", *files]
    )
    assert ("POST", "/api/datasets/fm-il/pick/preupload/main") in fake_hub.requests
    assert ("POST", "/api/datasets/fm-il/pick/commit/main") in fake_hub.requests
    # Unchanged files are skipped by the client (preupload returns their oid): no new commit.
    again = api.upload_folder(repo_id="fm-il/pick", repo_type="dataset", folder_path=tmp_path / "ds")
    assert again.oid == info.oid


def test_tags_branches_refs_tree_and_deletes(fake_hub: FakeHub, tmp_path: Path) -> None:
    _folder(tmp_path / "ds")
    api = HfApi()
    api.create_repo("fm-il/pick", repo_type="dataset")
    first = api.upload_folder(repo_id="fm-il/pick", repo_type="dataset", folder_path=tmp_path / "ds").oid
    api.create_tag("fm-il/pick", tag="v3.0", repo_type="dataset")
    api.create_tag("fm-il/pick", tag="v3.0", repo_type="dataset", exist_ok=True)
    api.create_branch("fm-il/pick", branch="v3.0-work", revision="v3.0", repo_type="dataset")
    api.create_branch("fm-il/pick", branch="v3.0-work", repo_type="dataset", exist_ok=True)
    upload_file(path_or_fileobj=b"more\n", path_in_repo="more.txt", repo_id="fm-il/pick", repo_type="dataset",
                revision="v3.0-work")  # fmt: skip

    refs = api.list_repo_refs("fm-il/pick", repo_type="dataset")
    assert {b.name for b in refs.branches} == {"main", "v3.0-work"}
    assert [(t.name, t.ref, t.target_commit) for t in refs.tags] == [("v3.0", "refs/tags/v3.0", first)]
    assert "more.txt" in api.list_repo_files("fm-il/pick", repo_type="dataset", revision="v3.0-work")
    assert "more.txt" not in api.list_repo_files("fm-il/pick", repo_type="dataset", revision="v3.0")
    assert api.revision_exists("fm-il/pick", "v3.0", repo_type="dataset")
    assert not api.revision_exists("fm-il/pick", "v9.9", repo_type="dataset")

    top = {(e.path, type(e).__name__) for e in api.list_repo_tree("fm-il/pick", repo_type="dataset")}
    assert top == {(".gitattributes", "RepoFile"), ("top.txt", "RepoFile"), ("data", "RepoFolder"),
                   ("meta", "RepoFolder")}  # fmt: skip
    [deep] = api.list_repo_tree("fm-il/pick", "data/chunk-000/deep", repo_type="dataset", expand=True)
    assert deep.path == "data/chunk-000/deep/notes.txt" and deep.last_commit.oid == first
    paths = api.get_paths_info("fm-il/pick", ["top.txt", "data", "nope"], repo_type="dataset")
    assert [(p.path, type(p).__name__) for p in paths] == [("top.txt", "RepoFile"), ("data", "RepoFolder")]

    api.delete_folder("data/chunk-000/deep", repo_id="fm-il/pick", repo_type="dataset")
    api.delete_file("top.txt", repo_id="fm-il/pick", repo_type="dataset")
    assert sorted(fake_hub.files("dataset", "fm-il/pick")) == [".gitattributes", "data/chunk-000/file-000.bin",
                                                               "meta/info.json"]  # fmt: skip
    with pytest.raises(RemoteEntryNotFoundError):
        api.delete_file("top.txt", repo_id="fm-il/pick", repo_type="dataset")
    commits = api.list_repo_commits("fm-il/pick", repo_type="dataset")
    assert [c.title for c in commits][-1] == "initial commit" and len(commits) == 4

    # What LeRobotDataset.push_to_hub does to re-tag: delete (a missing tag is RevisionNotFoundError), then tag.
    api.delete_tag("fm-il/pick", tag="v3.0", repo_type="dataset")
    with pytest.raises(RevisionNotFoundError):
        api.delete_tag("fm-il/pick", tag="v3.0", repo_type="dataset")
    api.create_tag("fm-il/pick", tag="v3.0", revision="main", repo_type="dataset")
    api.delete_branch("fm-il/pick", branch="v3.0-work", repo_type="dataset")
    assert fake_hub.refs("dataset", "fm-il/pick")["branches"].keys() == {"main"}


def test_snapshot_download_at_tag_into_fresh_cache_then_offline(fake_hub: FakeHub, tmp_path: Path) -> None:
    files = _folder(tmp_path / "ds")
    api = HfApi()
    api.create_repo("fm-il/pick", repo_type="dataset")
    tagged = api.upload_folder(repo_id="fm-il/pick", repo_type="dataset", folder_path=tmp_path / "ds").oid
    api.create_tag("fm-il/pick", tag="v3.0", repo_type="dataset")
    upload_file(
        path_or_fileobj=b"after the tag\n", path_in_repo="top.txt", repo_id="fm-il/pick", repo_type="dataset"
    )

    path = Path(snapshot_download("fm-il/pick", repo_type="dataset", revision="v3.0"))
    assert path == Path(constants.HF_HUB_CACHE) / "datasets--fm-il--pick" / "snapshots" / tagged
    assert path.is_relative_to(tmp_path)  # the fixture's fresh cache, not the user's
    assert _snapshot_files(path) == {".gitattributes": GITATTRIBUTES, **files}  # byte for byte, at the tag
    assert (path.parents[1] / "refs" / "v3.0").read_text() == tagged

    # Offline: the cached snapshot is found without a single request.
    seen = len(fake_hub.requests)
    assert (
        Path(snapshot_download("fm-il/pick", repo_type="dataset", revision="v3.0", local_files_only=True))
        == path
    )
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(constants, "HF_HUB_OFFLINE", True)  # what HF_HUB_OFFLINE=1 sets at import
        assert Path(snapshot_download("fm-il/pick", repo_type="dataset", revision="v3.0")) == path
    assert len(fake_hub.requests) == seen
    with pytest.raises(LocalEntryNotFoundError):  # main was never downloaded
        snapshot_download("fm-il/pick", repo_type="dataset", local_files_only=True)


def test_hf_hub_download_one_file(fake_hub: FakeHub) -> None:
    fake_hub.create_repo("model", "fm-il/policy")  # seeded server-side, read with the real client
    sha = fake_hub.commit("model", "fm-il/policy", {"model.safetensors": BINARY, "config.json": b"{}"})
    path = Path(hf_hub_download("fm-il/policy", "model.safetensors"))
    assert (
        path.read_bytes() == BINARY
        and path.parent.name == sha
        and path.is_relative_to(Path(constants.HF_HUB_CACHE))
    )
    assert ("HEAD", "/fm-il/policy/resolve/main/model.safetensors") in fake_hub.requests
    assert Path(hf_hub_download("fm-il/policy", "config.json", revision=sha[:7])).read_bytes() == b"{}"
    assert Path(hf_hub_download("fm-il/policy", "model.safetensors", local_files_only=True)) == path
    with pytest.raises(RemoteEntryNotFoundError):
        hf_hub_download("fm-il/policy", "missing.json")
    with pytest.raises(RevisionNotFoundError):
        hf_hub_download("fm-il/policy", "config.json", revision="v9.9")
    with pytest.raises(RepositoryNotFoundError):
        hf_hub_download("fm-il/nothing", "config.json")
    # Module-level HfApi objects (made before the fixture) were repointed too.
    assert MODULE_API.endpoint == fake_hub.endpoint and MODULE_API.repo_exists("fm-il/policy")


def test_dataset_card_push_to_hub_validates_at_the_fake(fake_hub: FakeHub) -> None:
    HfApi().create_repo("fm-il/pick", repo_type="dataset")
    card = DatasetCard("---\nlicense: apache-2.0\ntags:\n- fm-il\n- LeRobot\n---\n# Pick\n\nFrames.\n")
    card.push_to_hub("fm-il/pick", repo_type="dataset")
    assert fake_hub.files("dataset", "fm-il/pick")["README.md"] == str(card).encode()
    assert (
        fake_hub.requests.count(("POST", "/api/validate-yaml")) >= 2
    )  # RepoCard.validate, then the commit's check
    assert HfApi().dataset_info("fm-il/pick").card_data.tags == ["fm-il", "LeRobot"]

    # A card object always re-serialises valid YAML, so send broken front matter as raw text: through the
    # patched RepoCard.validate, and as a README.md commit (HfApi checks it at the fake first).
    broken = "---\nlicense: [unclosed\n---\n# Broken\n"
    with pytest.raises(ValueError, match="Invalid YAML"):
        DatasetCard.validate(_Raw(broken))  # type: ignore[arg-type]
    head = fake_hub.refs("dataset", "fm-il/pick")["branches"]["main"]
    with pytest.raises(ValueError, match="Invalid metadata in README.md"):
        upload_file(
            path_or_fileobj=broken.encode(),
            path_in_repo="README.md",
            repo_id="fm-il/pick",
            repo_type="dataset",
        )
    assert fake_hub.refs("dataset", "fm-il/pick")["branches"]["main"] == head  # nothing committed


class _Raw:
    """Stands in for a card whose text is exactly ``content`` (``RepoCard.validate`` only uses ``str()``)."""

    repo_type = "dataset"

    def __init__(self, content: str) -> None:
        self.content = content

    def __str__(self) -> str:
        return self.content


def test_pull_request_commit(fake_hub: FakeHub) -> None:
    fake_hub.create_repo("model", "fm-il/policy")
    info = upload_file(path_or_fileobj=b"w", path_in_repo="w.bin", repo_id="fm-il/policy", create_pr=True)
    assert info.pr_revision == "refs/pr/1" and info.pr_num == 1
    assert "w.bin" in fake_hub.files("model", "fm-il/policy", revision="refs/pr/1")
    assert "w.bin" not in fake_hub.files("model", "fm-il/policy")
    refs = HfApi().list_repo_refs("fm-il/policy", include_pull_requests=True)
    assert [(p.ref, p.target_commit) for p in refs.pull_requests] == [("refs/pr/1", info.oid)]
    assert Path(hf_hub_download("fm-il/policy", "w.bin", revision="refs/pr/1")).read_bytes() == b"w"


def test_unknown_route_is_a_visible_404(fake_hub: FakeHub) -> None:
    response = get_session().get(f"{fake_hub.endpoint}/api/spaces/fm-il/demo/runtime")
    assert response.status_code == 404 and "no route" in response.json()["error"]
    assert fake_hub.unhandled == [("GET", "/api/spaces/fm-il/demo/runtime")]


def test_range_request_resumes(fake_hub: FakeHub) -> None:
    fake_hub.create_repo("model", "fm-il/policy")
    fake_hub.commit("model", "fm-il/policy", {"w.bin": BINARY})
    url = f"{fake_hub.endpoint}/fm-il/policy/resolve/main/w.bin"
    response = get_session().get(url, headers={"Range": "bytes=10-"})
    assert response.status_code == 206 and response.content == BINARY[10:]
    assert response.headers["Content-Range"] == f"bytes 10-{len(BINARY) - 1}/{len(BINARY)}"


def test_hub_state_survives_a_restart(tmp_path: Path) -> None:
    with FakeHub(tmp_path / "hub") as hub:
        hub.create_repo("dataset", "fm-il/pick")
        hub.commit("dataset", "fm-il/pick", {"a.txt": b"a"})
    assert FakeHub(tmp_path / "hub").files("dataset", "fm-il/pick")["a.txt"] == b"a"
