"""A real HTTP server on 127.0.0.1 that stands in for the Hugging Face Hub, and a pytest fixture for it.

Why: code that uploads to or downloads from the Hub should be tested through the *real*
``huggingface_hub`` client (URL building, NDJSON commits, ETag / ``X-Repo-Commit`` headers, the
snapshot cache layout, the offline fallback) and not through mocks, and the tests must not need the
network. ``FakeHub`` answers the Hub endpoints that client (1.x) and LeRobot actually call for repos,
commits, refs, trees and file downloads, with the request and response shapes the client parses.

Repos live on disk under the folder given to ``FakeHub``: blobs are content addressed (git blob sha1,
which is also the ETag the Hub serves for regular files) and each repo is one JSON file of refs and
commits, each commit holding the full ``path -> blob`` map. New repos get an "initial commit" with a
``.gitattributes`` file, as on the Hub, so listings and snapshots include it.

Left out on purpose: preupload answers "regular" for every file, so there is no LFS / Xet traffic;
no pagination; ``.gitignore`` rules are not applied; no gated repos, Spaces runtime, discussions or
bucket endpoints. Unknown routes get a 404 JSON error, are logged and recorded in ``FakeHub.unhandled``
so a missing endpoint is visible instead of looking like a missing file. A bug in the fake itself is
a 500, recorded in ``FakeHub.errors`` (the fixture fails the test at teardown if there is one).

Only the stdlib serves HTTP; PyYAML (a dependency of huggingface_hub) parses card front matter.
"""

from __future__ import annotations

import base64
import hashlib
import json
import logging
import os
import re
import sys
import threading
import traceback
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, unquote, urlsplit

import pytest
import yaml

logger = logging.getLogger("fake_hub")

TOKEN = "hf_test"  # what the fixture puts in HF_TOKEN; the server accepts any bearer token for writes
_TYPES = {"models": "model", "datasets": "dataset", "spaces": "space"}
_URL_PREFIX = {"model": "", "dataset": "datasets/", "space": "spaces/"}
_SHA = re.compile(r"[0-9a-f]{7,40}")
# (method, first path segment after the repo id) -> whether more segments must follow.
_REPO_ROUTES = {
    ("GET", ""): False,
    ("GET", "revision"): True,
    ("GET", "refs"): False,
    ("GET", "tree"): True,
    ("GET", "commits"): True,
    ("POST", "paths-info"): True,
    ("POST", "preupload"): True,
    ("POST", "commit"): True,
    ("POST", "tag"): True,
    ("DELETE", "tag"): True,
    ("POST", "branch"): True,
    ("DELETE", "branch"): True,
}
# Same shape as huggingface_hub.repocard's front-matter regex: a leading "---" block.
_FRONT_MATTER = re.compile(r"^(\s*---[\r\n]+)([\S\s]*?)([\r\n]+---(\r\n|\n|$))")
GITATTRIBUTES = (
    b"*.bin filter=lfs diff=lfs merge=lfs -text\n"
    b"*.parquet filter=lfs diff=lfs merge=lfs -text\n"
    b"*.safetensors filter=lfs diff=lfs merge=lfs -text\n"
    b"*.mp4 filter=lfs diff=lfs merge=lfs -text\n"
)


def git_blob_sha(data: bytes) -> str:
    """The git blob id of ``data``: what the Hub uses as a regular file's oid and ETag."""
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def _now() -> str:
    """A timestamp in the one format ``huggingface_hub.utils.parse_datetime`` accepts."""
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _norm_type(repo_type: str | None) -> str:
    repo_type = repo_type or "model"
    if repo_type not in _URL_PREFIX:
        raise ValueError(f"unknown repo type {repo_type!r}")
    return repo_type


def front_matter(content: str) -> dict[str, Any] | None:
    """The card's YAML metadata (``None`` without a front-matter block); ``ValueError`` if it doesn't parse."""
    match = _FRONT_MATTER.search(content)
    if match is None:
        return None
    try:
        data = yaml.safe_load(match.group(2))
    except yaml.YAMLError as e:
        raise ValueError(f"Invalid YAML in README.md metadata: {e}") from e
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ValueError("README.md metadata must be a YAML mapping")
    return data


class HubError(Exception):
    """An error answered the way the Hub does: JSON body, and ``X-Error-Code`` so the client raises
    ``RepositoryNotFoundError`` / ``RevisionNotFoundError`` / ``RemoteEntryNotFoundError``."""

    def __init__(
        self, status: int, message: str, code: str | None = None, headers: dict[str, str] | None = None
    ):
        super().__init__(message)
        self.status, self.message, self.code, self.headers = status, message, code, headers or {}

    def response(self) -> Response:
        # Header values must be latin-1 for http.server: escape anything else (e.g. a non-ASCII path).
        headers = {
            "X-Error-Message": self.message.encode("ascii", "backslashreplace").decode(),
            **self.headers,
        }
        if self.code:
            headers["X-Error-Code"] = self.code
        return _json(self.status, {"error": self.message}, headers)


@dataclass
class Response:
    status: int
    body: bytes = b""
    headers: dict[str, str] = field(default_factory=dict)


def _json(status: int, obj: Any, headers: dict[str, str] | None = None) -> Response:
    return Response(status, json.dumps(obj).encode(), {"Content-Type": "application/json", **(headers or {})})


@dataclass
class _Repo:
    """One repo: refs and commits. A commit is ``{"parent", "files": {path: {"oid", "size"}}, "title",
    "message", "date"}``; ``prs`` maps a pull-request number to its head commit."""

    repo_type: str
    repo_id: str
    private: bool
    created_at: str
    branches: dict[str, str] = field(default_factory=dict)
    tags: dict[str, str] = field(default_factory=dict)
    prs: dict[str, str] = field(default_factory=dict)
    commits: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def url_path(self) -> str:
        return _URL_PREFIX[self.repo_type] + self.repo_id


class FakeHub:
    """The fake Hub: ``start()`` serves it on a free port of 127.0.0.1 (``endpoint``), ``stop()`` ends it.

    Inspect what the client did with ``files()``, ``refs()``, ``commits()``, ``requests`` (every
    ``(method, path)`` received, path without the query string, not URL-decoded), ``request_log``
    (the same with query and whether a token was sent), ``unhandled`` and ``errors``. Seed repos
    without the client with ``create_repo()`` and ``commit()``.
    """

    def __init__(self, root: str | Path, *, user: str = "test-user") -> None:
        self.root = Path(root)
        self.user = user  # whoami's name, and the namespace of repos created without one
        self.requests: list[tuple[str, str]] = []
        self.request_log: list[dict[str, Any]] = []
        self.unhandled: list[tuple[str, str]] = []
        self.errors: list[str] = []
        self._lock = threading.RLock()
        self._repos: dict[tuple[str, str], _Repo] = {}
        self._server: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None
        self._counter = 0
        for path in sorted((self.root / "repos").glob("*/*.json")):  # a restarted hub keeps its repos
            repo = _Repo(**json.loads(path.read_text()))
            self._repos[(repo.repo_type, repo.repo_id)] = repo

    # ------------------------------------------------------------------------------------ lifecycle

    def start(self) -> FakeHub:
        if self._server is not None:
            return self
        server = ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
        server.hub = self  # type: ignore[attr-defined]
        self._server = server
        self._thread = threading.Thread(
            target=server.serve_forever, kwargs={"poll_interval": 0.05}, name="fake-hub", daemon=True
        )
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._server is None:
            return
        self._server.shutdown()
        self._server.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self._server = self._thread = None

    def __enter__(self) -> FakeHub:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def endpoint(self) -> str:
        """``http://127.0.0.1:<port>``: what ``HF_ENDPOINT`` must be."""
        if self._server is None:
            raise RuntimeError("FakeHub is not started")
        return f"http://127.0.0.1:{self._server.server_address[1]}"

    # ----------------------------------------------------------------------------------- inspection

    def files(self, repo_type: str | None, repo_id: str, revision: str = "main") -> dict[str, bytes]:
        """Every file of the repo at ``revision`` (branch, tag or commit), ``path -> content``."""
        with self._lock:
            repo = self._get(repo_type, repo_id)
            snapshot = repo.commits[self._resolve(repo, revision)]["files"]
            return {path: self._read_blob(f["oid"]) for path, f in sorted(snapshot.items())}

    def refs(self, repo_type: str | None, repo_id: str) -> dict[str, dict[str, str]]:
        """``{"branches": {name: sha}, "tags": {name: sha}, "pull_requests": {"refs/pr/N": sha}}``."""
        with self._lock:
            repo = self._get(repo_type, repo_id)
            prs = {f"refs/pr/{n}": sha for n, sha in repo.prs.items()}
            return {"branches": dict(repo.branches), "tags": dict(repo.tags), "pull_requests": prs}

    def commits(self, repo_type: str | None, repo_id: str, revision: str = "main") -> list[dict[str, Any]]:
        """The history of ``revision``, newest first: ``{"oid", "title", "message", "date", "paths"}``."""
        with self._lock:
            repo = self._get(repo_type, repo_id)
            return [
                {
                    "oid": sha,
                    "title": c["title"],
                    "message": c["message"],
                    "date": c["date"],
                    "paths": sorted(c["files"]),
                }
                for sha, c in self._history(repo, self._resolve(repo, revision))
            ]

    def repos(self) -> list[tuple[str, str]]:
        """``(repo_type, repo_id)`` of every repo."""
        with self._lock:
            return sorted(self._repos)

    # -------------------------------------------------------------------------------------- seeding

    def create_repo(self, repo_type: str | None, repo_id: str, *, private: bool = False) -> str:
        """Create a repo (with the Hub's initial ``.gitattributes`` commit); returns that commit's sha."""
        repo_type = _norm_type(repo_type)
        with self._lock:
            if (repo_type, repo_id) in self._repos:
                raise HubError(409, f"You already created this {repo_type} repo")
            repo = _Repo(repo_type, repo_id, private, _now())
            sha = self._new_commit(
                repo, None, {".gitattributes": self._put_blob(GITATTRIBUTES)}, "initial commit"
            )
            repo.branches["main"] = sha
            self._repos[(repo_type, repo_id)] = repo
            self._save(repo)
            return sha

    def commit(
        self,
        repo_type: str | None,
        repo_id: str,
        add: dict[str, bytes] | None = None,
        delete: Iterable[str] = (),
        *,
        message: str = "seed",
        branch: str = "main",
    ) -> str:
        """Commit ``add`` (``path -> bytes``) and deletions to ``branch`` without the client; returns the sha."""
        with self._lock:
            repo = self._get(repo_type, repo_id)
            head = repo.branches[branch]
            snapshot = dict(repo.commits[head]["files"])
            for path in delete:
                del snapshot[path]
            for path, data in (add or {}).items():
                snapshot[path] = self._put_blob(data)
            sha = self._new_commit(repo, head, snapshot, message)
            repo.branches[branch] = sha
            self._save(repo)
            return sha

    # ------------------------------------------------------------------------------------- storage

    def _put_blob(self, data: bytes) -> dict[str, Any]:
        oid = git_blob_sha(data)
        path = self.root / "blobs" / oid[:2] / oid
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".tmp{threading.get_ident()}")
            tmp.write_bytes(data)
            tmp.replace(path)
        return {"oid": oid, "size": len(data)}

    def _read_blob(self, oid: str) -> bytes:
        return (self.root / "blobs" / oid[:2] / oid).read_bytes()

    def _save(self, repo: _Repo) -> None:
        path = self.root / "repos" / f"{repo.repo_type}s" / f"{repo.repo_id.replace('/', '--')}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(repo.__dict__, indent=1))
        tmp.replace(path)

    def _new_commit(
        self, repo: _Repo, parent: str | None, files: dict[str, dict[str, Any]], title: str, message: str = ""
    ) -> str:
        self._counter += 1
        date = _now()
        ident = json.dumps([repo.repo_id, parent, files, title, message, date, self._counter], sort_keys=True)
        sha = hashlib.sha1(ident.encode()).hexdigest()
        repo.commits[sha] = {
            "parent": parent,
            "files": files,
            "title": title,
            "message": message,
            "date": date,
        }
        return sha

    def _get(self, repo_type: str | None, repo_id: str, token: str | None = "any") -> _Repo:
        repo = self._repos.get((_norm_type(repo_type), repo_id))
        if repo is None or (repo.private and not token):
            raise HubError(404, f"Repository not found: {repo_type}s/{repo_id}", "RepoNotFound")
        return repo

    def _resolve(self, repo: _Repo, revision: str) -> str:
        """A branch, tag, ``refs/heads|tags|pr/...`` ref, or a (short) commit sha, to a commit sha."""
        rev = revision
        for prefix, refs in (("refs/heads/", repo.branches), ("refs/tags/", repo.tags)):
            if rev.startswith(prefix) and rev[len(prefix) :] in refs:
                return refs[rev[len(prefix) :]]
        if rev in repo.branches:
            return repo.branches[rev]
        if rev in repo.tags:
            return repo.tags[rev]
        if rev.startswith("refs/pr/") and rev[len("refs/pr/") :] in repo.prs:
            return repo.prs[rev[len("refs/pr/") :]]
        if _SHA.fullmatch(rev):
            matches = [sha for sha in repo.commits if sha.startswith(rev)]
            if len(matches) == 1:
                return matches[0]
        raise HubError(404, f"Invalid rev id: {revision}", "RevisionNotFound")

    def _history(self, repo: _Repo, sha: str | None) -> Iterator[tuple[str, dict[str, Any]]]:
        while sha is not None:
            yield sha, repo.commits[sha]
            sha = repo.commits[sha]["parent"]

    # -------------------------------------------------------------------------------------- routing

    def handle(
        self, method: str, raw_path: str, query: dict[str, list[str]], body: bytes, headers: Any
    ) -> Response:
        """Answer one request (called by the HTTP handler, one thread per connection)."""
        auth = headers.get("Authorization") or ""
        token = auth[len("Bearer ") :].strip() if auth.startswith("Bearer ") else None
        with self._lock:
            self.requests.append((method, raw_path))
            self.request_log.append({"method": method, "path": raw_path, "query": query, "token": token})
        # Split before decoding: the client sends a revision or tree path with "/" as one %2F-encoded segment.
        segs = [unquote(s) for s in raw_path.split("/")[1:]]
        try:
            with self._lock:
                response = self._route(method, segs, query, body, token)
        except HubError as e:
            return e.response()
        except Exception:
            tb = traceback.format_exc()
            logger.error("fake hub: error on %s %s\n%s", method, raw_path, tb)
            with self._lock:
                self.errors.append(f"{method} {raw_path}\n{tb}")
            return _json(500, {"error": "fake hub internal error (see FakeHub.errors)"})
        if response is None:
            logger.warning("fake hub: no route for %s %s", method, raw_path)
            with self._lock:
                self.unhandled.append((method, raw_path))
            return _json(
                404, {"error": f"fake hub: no route for {method} {raw_path}"}, {"X-Fake-Hub": "unhandled"}
            )
        return response

    def _route(
        self, method: str, segs: list[str], query: dict[str, list[str]], body: bytes, token: str | None
    ) -> Response | None:
        if segs[:1] == ["api"]:
            return self._route_api(method, segs[1:], query, body, token)
        # File download: /{repo_id}/resolve/{rev}/{path} for models, /{datasets|spaces}/{repo_id}/resolve/... else.
        if method in ("GET", "HEAD"):
            repo_type, rest = ("model", segs)
            if segs and segs[0] in ("datasets", "spaces"):
                repo_type, rest = _TYPES[segs[0]], segs[1:]
            if len(rest) >= 5 and rest[2] == "resolve":
                return self._resolve_file(repo_type, "/".join(rest[:2]), rest[3], "/".join(rest[4:]), token)
        return None

    def _route_api(
        self, method: str, segs: list[str], query: dict[str, list[str]], body: bytes, token: str | None
    ) -> Response | None:
        route = (method, "/".join(segs))
        if route == ("GET", "whoami-v2"):
            self._require_token(token)
            token_info = {"type": "access_token", "accessToken": {"displayName": "test", "role": "write"}}
            return _json(
                200,
                {"type": "user", "name": self.user, "fullname": "Test User", "orgs": [], "auth": token_info},
            )
        if route == ("GET", "agent-harnesses"):  # huggingface_hub fetches this to build its user agent
            return _json(200, {"standardEnvVars": [], "harnesses": {}})
        if route == ("POST", "repos/create"):
            return self._api_create_repo(json.loads(body or b"{}"), token)
        if route == ("DELETE", "repos/delete"):
            return self._api_delete_repo(json.loads(body or b"{}"), token)
        if route == ("POST", "validate-yaml"):
            return self._api_validate_yaml(json.loads(body or b"{}"))
        if len(segs) < 3 or segs[0] not in _TYPES:
            return None
        repo_type, repo_id, tail = _TYPES[segs[0]], f"{segs[1]}/{segs[2]}", segs[3:]
        action, args = (tail[0], tail[1:]) if tail else ("", [])
        if (method, action) not in _REPO_ROUTES or (_REPO_ROUTES[(method, action)] and not args):
            return None  # unknown: decided before the repo lookup, so it is never mistaken for a missing repo
        if method != "GET" and action != "paths-info":  # paths-info is a read, sent as a form POST
            self._require_token(token)
        repo = self._get(repo_type, repo_id, token)
        one = "/".join(args)  # the client %2F-encodes a revision/branch/tag into one segment
        flag = _flag_getter(query)
        match (method, action):
            case ("GET", ""):
                return _json(200, self._repo_info(repo, repo.branches["main"], flag("blobs")))
            case ("GET", "revision"):
                return _json(200, self._repo_info(repo, self._resolve(repo, one), flag("blobs")))
            case ("GET", "refs"):
                return _json(200, self._refs_json(repo, flag("include_prs")))
            case ("GET", "tree"):
                sha = self._resolve(repo, args[0])
                return _json(
                    200, self._tree(repo, sha, "/".join(args[1:]), flag("recursive"), flag("expand"))
                )
            case ("GET", "commits"):
                return _json(200, self._commits_json(repo, self._resolve(repo, one)))
            case ("POST", "paths-info"):
                form = parse_qs(body.decode())
                expand = form.get("expand", ["false"])[0].lower() in ("1", "true")
                return _json(
                    200, self._paths_info(repo, self._resolve(repo, one), form.get("paths", []), expand)
                )
            case ("POST", "preupload"):
                return _json(200, self._preupload(repo, self._resolve(repo, one), json.loads(body or b"{}")))
            case ("POST", "commit"):
                return _json(200, self._commit(repo, one, body, flag("create_pr")))
            case ("POST", "tag"):
                return self._create_tag(repo, one, json.loads(body or b"{}"))
            case ("DELETE", "tag"):
                if repo.tags.pop(one, None) is None:
                    raise HubError(404, f"Tag {one} not found", "RevisionNotFound")
                self._save(repo)
                return _json(200, {})
            case ("POST", "branch"):
                return self._create_branch(repo, one, json.loads(body or b"{}"))
            case ("DELETE", "branch"):
                if one == "main":
                    raise HubError(403, "Cannot delete the default branch")
                if repo.branches.pop(one, None) is None:
                    raise HubError(404, f"Branch {one} not found", "RevisionNotFound")
                self._save(repo)
                return _json(200, {})
        return None

    @staticmethod
    def _require_token(token: str | None) -> None:
        if not token:
            raise HubError(401, "fake hub: this request needs an 'Authorization: Bearer <token>' header")

    # ------------------------------------------------------------------------------------ endpoints

    def _repo_url(self, repo: _Repo) -> str:
        return f"{self.endpoint}/{repo.url_path}"

    def _api_create_repo(self, payload: dict[str, Any], token: str | None) -> Response:
        self._require_token(token)
        repo_type = _norm_type(payload.get("type"))
        repo_id = f"{payload.get('organization') or self.user}/{payload['name']}"
        private = payload.get("visibility") == "private" or bool(payload.get("private"))
        url = f"{self.endpoint}/{_URL_PREFIX[repo_type]}{repo_id}"
        if (repo_type, repo_id) in self._repos:  # the client reads "url" from this 409 too (exist_ok=True)
            return _json(
                409,
                {"error": f"You already created this {repo_type} repo", "url": url},
                {"X-Error-Message": f"You already created this {repo_type} repo"},
            )
        self.create_repo(repo_type, repo_id, private=private)
        return _json(200, {"url": url, "name": repo_id, "id": hashlib.sha1(url.encode()).hexdigest()[:24]})

    def _api_delete_repo(self, payload: dict[str, Any], token: str | None) -> Response:
        self._require_token(token)
        repo = self._get(payload.get("type"), f"{payload.get('organization') or self.user}/{payload['name']}")
        del self._repos[(repo.repo_type, repo.repo_id)]
        (self.root / "repos" / f"{repo.repo_type}s" / f"{repo.repo_id.replace('/', '--')}.json").unlink()
        return _json(200, {})

    @staticmethod
    def _api_validate_yaml(payload: dict[str, Any]) -> Response:
        try:
            front_matter(payload.get("content", ""))
        except ValueError as e:
            return _json(400, {"errors": [{"message": str(e)}], "warnings": []})
        return _json(200, {"errors": [], "warnings": []})

    def _card_data(self, files: dict[str, dict[str, Any]]) -> dict[str, Any] | None:
        if "README.md" not in files:
            return None
        try:
            return front_matter(self._read_blob(files["README.md"]["oid"]).decode("utf-8", "replace"))
        except ValueError:
            return None

    def _repo_info(self, repo: _Repo, sha: str, blobs: bool) -> dict[str, Any]:
        """What ``ModelInfo`` / ``DatasetInfo`` are built from (``model_info``, ``dataset_info``, ``repo_info``)."""
        commit = repo.commits[sha]
        files = commit["files"]
        card = self._card_data(files)
        tags = (card or {}).get("tags") or []
        info: dict[str, Any] = {
            "_id": hashlib.sha1(repo.url_path.encode()).hexdigest()[:24],
            "id": repo.repo_id,
            "author": repo.repo_id.split("/")[0],
            "sha": sha,
            "lastModified": commit["date"],
            "createdAt": repo.created_at,
            "private": repo.private,
            "disabled": False,
            "gated": False,
            "downloads": 0,
            "likes": 0,
            "tags": [tags] if isinstance(tags, str) else list(tags),
            "siblings": [
                {"rfilename": path, **({"size": f["size"], "blobId": f["oid"]} if blobs else {})}
                for path, f in sorted(files.items())
            ],
        }
        if card is not None:
            info["cardData"] = card
        if repo.repo_type == "model":
            info["modelId"] = repo.repo_id
        if blobs:
            info["usedStorage"] = sum(f["size"] for f in files.values())
        return info

    def _refs_json(self, repo: _Repo, include_prs: bool) -> dict[str, Any]:
        def refs(kind: str, items: dict[str, str]) -> list[dict[str, str]]:
            return [
                {"name": n, "ref": f"refs/{kind}/{n}", "targetCommit": sha}
                for n, sha in sorted(items.items())
            ]

        data: dict[str, Any] = {
            "branches": refs("heads", repo.branches),
            "tags": refs("tags", repo.tags),
            "converts": [],
        }
        if include_prs:
            data["pullRequests"] = [
                {"name": n, "ref": f"refs/pr/{n}", "targetCommit": s} for n, s in repo.prs.items()
            ]
        return data

    def _last_commit(self, repo: _Repo, sha: str, path: str, is_dir: bool) -> dict[str, str]:
        """The newest commit (from ``sha`` back) that changed ``path``: ``lastCommit`` of an expanded tree entry."""

        def state(files: dict[str, dict[str, Any]]) -> Any:
            if not is_dir:
                return files.get(path, {}).get("oid")
            return sorted((p, f["oid"]) for p, f in files.items() if p.startswith(path + "/"))

        history = list(self._history(repo, sha))
        found_sha, found = history[-1]  # unchanged all the way back: the first commit made it
        for (newer_sha, newer), (_, older) in zip(history, history[1:], strict=False):
            if state(newer["files"]) != state(older["files"]):
                found_sha, found = newer_sha, newer
                break
        return {"id": found_sha, "title": found["title"], "date": found["date"]}

    def _entry(self, repo: _Repo, sha: str, path: str, expand: bool) -> dict[str, Any]:
        files = repo.commits[sha]["files"]
        if path in files:
            entry = {"type": "file", "oid": files[path]["oid"], "size": files[path]["size"], "path": path}
        else:
            under = sorted((p, f["oid"]) for p, f in files.items() if p.startswith(path + "/"))
            entry = {
                "type": "directory",
                "oid": hashlib.sha1(json.dumps(under).encode()).hexdigest(),
                "size": 0,
                "path": path,
            }
        if expand:
            entry["lastCommit"] = self._last_commit(repo, sha, path, entry["type"] == "directory")
        return entry

    def _tree(self, repo: _Repo, sha: str, path: str, recursive: bool, expand: bool) -> list[dict[str, Any]]:
        """``list_repo_tree`` / ``list_repo_files``: folders then files, all under ``path`` if ``recursive``."""
        files = repo.commits[sha]["files"]
        prefix = path.strip("/") + "/" if path.strip("/") else ""
        below = [p[len(prefix) :] for p in sorted(files) if p.startswith(prefix)]
        if prefix and not below:
            raise HubError(404, f"{path} does not exist on {sha}", "EntryNotFound")
        dirs: set[str] = set()
        leaves: list[str] = []
        for rel in below:
            parts = rel.split("/")
            if recursive:
                dirs.update("/".join(parts[:i]) for i in range(1, len(parts)))
                leaves.append(rel)
            elif len(parts) == 1:
                leaves.append(rel)
            else:
                dirs.add(parts[0])
        return [self._entry(repo, sha, prefix + p, expand) for p in sorted(dirs) + leaves]

    def _paths_info(self, repo: _Repo, sha: str, paths: list[str], expand: bool) -> list[dict[str, Any]]:
        files = repo.commits[sha]["files"]
        found = [p.strip("/") for p in paths]
        found = [p for p in found if p in files or any(f.startswith(p + "/") for f in files)]
        return [self._entry(repo, sha, p, expand) for p in found]

    def _commits_json(self, repo: _Repo, sha: str) -> list[dict[str, Any]]:
        return [
            {
                "id": s,
                "title": c["title"],
                "message": c["message"],
                "date": c["date"],
                "authors": [{"user": self.user}],
            }
            for s, c in self._history(repo, sha)
        ]

    def _preupload(self, repo: _Repo, sha: str, payload: dict[str, Any]) -> dict[str, Any]:
        """Every file "regular" (its bytes then come base64 in the commit), with the current oid so the
        client skips files that did not change."""
        files = repo.commits[sha]["files"]
        return {
            "files": [
                {
                    "path": f["path"],
                    "uploadMode": "regular",
                    "shouldIgnore": False,
                    "oid": files[f["path"]]["oid"] if f["path"] in files else None,
                }
                for f in payload.get("files", [])
            ],
            "commitOid": sha,
        }

    def _commit(self, repo: _Repo, revision: str, body: bytes, create_pr: bool) -> dict[str, Any]:
        """The NDJSON commit: a ``header`` line, then ``file`` / ``deletedFile`` / ``deletedFolder`` lines."""
        lines = [json.loads(line) for line in body.splitlines() if line.strip()]
        if not lines or lines[0].get("key") != "header":
            raise HubError(400, "commit payload must start with a header line")
        header = lines[0]["value"]
        if create_pr:  # a new PR ref from ``revision``, registered only once the commit succeeds
            target_kind, target, head = "pr", str(len(repo.prs) + 1), self._resolve(repo, revision)
        elif revision in repo.branches or revision.removeprefix("refs/heads/") in repo.branches:
            target_kind, target = "branch", revision.removeprefix("refs/heads/")
        elif revision.startswith("refs/pr/") and revision[len("refs/pr/") :] in repo.prs:
            target_kind, target = "pr", revision[len("refs/pr/") :]
        else:
            self._resolve(repo, revision)  # 404 RevisionNotFound if it is nothing at all
            raise HubError(400, f"Cannot commit to {revision}: not a branch")
        refs = repo.branches if target_kind == "branch" else repo.prs
        if not create_pr:
            head = refs[target]
        parent = header.get("parentCommit")
        if parent and not head.startswith(parent):
            raise HubError(412, "A commit has happened since. Please refresh and try again.")
        files = dict(repo.commits[head]["files"])
        for line in lines[1:]:
            key, value = line.get("key"), line.get("value", {})
            path = value.get("path", "")
            if key == "file":
                content = value.get("content", "")
                data = base64.b64decode(content) if value.get("encoding") == "base64" else content.encode()
                files[path] = self._put_blob(data)
            elif key == "deletedFile":
                if files.pop(path, None) is None:
                    raise HubError(404, f"A file with this name doesn't exist: {path}", "EntryNotFound")
            elif key == "deletedFolder":
                doomed = [p for p in files if p.startswith(path.rstrip("/") + "/")]
                if not doomed:
                    raise HubError(404, f"A folder with this name doesn't exist: {path}", "EntryNotFound")
                for p in doomed:
                    del files[p]
            elif key == "lfsFile":
                raise HubError(
                    400, "fake hub: LFS files are not supported (preupload says every file is regular)"
                )
            else:
                raise HubError(400, f"fake hub: unknown commit operation {key!r}")
        sha = self._new_commit(repo, head, files, header.get("summary", ""), header.get("description", ""))
        refs[target] = sha
        self._save(repo)
        url = self._repo_url(repo)
        return {
            "success": True,
            "commitOid": sha,
            "commitUrl": f"{url}/commit/{sha}",
            "hookOutput": "",
            "pullRequestUrl": f"{url}/discussions/{target}" if target_kind == "pr" else None,
        }

    def _create_tag(self, repo: _Repo, revision: str, payload: dict[str, Any]) -> Response:
        sha = self._resolve(repo, revision)
        tag = payload.get("tag", "")
        if tag in repo.tags:
            raise HubError(409, f"Tag {tag} already exists")
        repo.tags[tag] = sha
        self._save(repo)
        return _json(200, {"name": tag, "ref": f"refs/tags/{tag}", "targetCommit": sha})

    def _create_branch(self, repo: _Repo, branch: str, payload: dict[str, Any]) -> Response:
        if branch in repo.branches:
            raise HubError(409, f"Branch {branch} already exists")
        start = payload.get("startingPoint")
        repo.branches[branch] = self._resolve(repo, start) if start else repo.branches["main"]
        self._save(repo)
        return _json(200, {})

    def _resolve_file(
        self, repo_type: str, repo_id: str, revision: str, path: str, token: str | None
    ) -> Response:
        """``/resolve``: the headers ``get_hf_file_metadata`` reads (``X-Repo-Commit``, ``ETag``,
        ``Content-Length``), 200 with no redirect since every file is regular, and byte ranges."""
        repo = self._get(repo_type, repo_id, token)
        sha = self._resolve(repo, revision)
        info = repo.commits[sha]["files"].get(path)
        if info is None:
            raise HubError(404, f"Entry not found: {path}", "EntryNotFound", {"X-Repo-Commit": sha})
        headers = {
            "Content-Type": "application/octet-stream",
            "ETag": f'"{info["oid"]}"',
            "X-Repo-Commit": sha,
            "Accept-Ranges": "bytes",
        }
        data = self._read_blob(info["oid"])
        return Response(200, data, headers)


def _flag_getter(query: dict[str, list[str]]) -> Callable[[str], bool]:
    def flag(name: str) -> bool:
        return (query.get(name) or ["false"])[0].lower() in ("1", "true")

    return flag


class _Handler(BaseHTTPRequestHandler):
    """HTTP plumbing only: read the body, hand the request to ``FakeHub.handle``, write the response."""

    protocol_version = "HTTP/1.1"  # keep-alive, like the Hub; every response carries Content-Length
    server: ThreadingHTTPServer

    def _read_body(self) -> bytes:
        if self.headers.get("Transfer-Encoding", "").lower() == "chunked":
            chunks = []
            while size := int(self.rfile.readline().split(b";")[0].strip() or b"0", 16):
                chunks.append(self.rfile.read(size))
                self.rfile.readline()
            while self.rfile.readline().strip():  # trailers
                pass
            return b"".join(chunks)
        length = int(self.headers.get("Content-Length") or 0)
        return self.rfile.read(length) if length else b""

    def _dispatch(self) -> None:
        split = urlsplit(self.path)
        body = self._read_body()
        hub: FakeHub = self.server.hub  # type: ignore[attr-defined]
        response = hub.handle(self.command, split.path, parse_qs(split.query), body, self.headers)
        data = response.body
        status, headers = response.status, dict(response.headers)
        range_header = self.headers.get("Range")
        if status == 200 and range_header and "ETag" in headers:  # resumable download of a resolved file
            match = re.fullmatch(r"bytes=(\d*)-(\d*)", range_header.strip())
            if match and (match.group(1) or match.group(2)):
                size = len(data)
                start = int(match.group(1)) if match.group(1) else max(size - int(match.group(2)), 0)
                end = min(int(match.group(2)), size - 1) if match.group(1) and match.group(2) else size - 1
                if start >= size:
                    status, data, headers = 416, b"", {"Content-Range": f"bytes */{size}"}
                else:
                    status, data = 206, data[start : end + 1]
                    headers["Content-Range"] = f"bytes {start}-{end}/{size}"
        self.send_response(status)
        for key, value in headers.items():
            self.send_header(key, value)
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(data)

    do_GET = do_HEAD = do_POST = do_PUT = do_DELETE = do_PATCH = _dispatch

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (BaseHTTPRequestHandler's name)
        logger.debug("fake hub: " + format, *args)


# ---------------------------------------------------------------------------------- pointing clients


def _validate_card_at_endpoint(self: Any, repo_type: str | None = None) -> None:
    """``RepoCard.validate``, posting to ``{HF_ENDPOINT}/api/validate-yaml`` instead of the hard-coded
    ``https://huggingface.co/api/validate-yaml`` of huggingface_hub 1.x (which ignores ``HF_ENDPOINT``,
    so ``card.push_to_hub`` would try the real Hub). Same body, headers and error handling, same
    client HTTP stack (``get_session()``, whose hooks also enforce offline mode)."""
    from huggingface_hub import constants
    from huggingface_hub.errors import HfHubHTTPError
    from huggingface_hub.utils import get_session, hf_raise_for_status

    body = {"repoType": repo_type or self.repo_type, "content": str(self)}
    response = get_session().post(
        f"{constants.ENDPOINT}/api/validate-yaml", json=body, headers={"Accept": "text/plain"}
    )
    try:
        hf_raise_for_status(response)
    except HfHubHTTPError as exc:
        if response.status_code == 400:
            raise ValueError(response.text) from exc
        raise


@dataclass
class _Swap:
    """One module-level value to replace in every loaded module (of ``prefixes``) that holds it."""

    name: str
    prefixes: tuple[str, ...]
    original: Any
    fake: Any


_MISSING = object()


def _modules(prefixes: tuple[str, ...]) -> Iterator[Any]:
    """Loaded modules whose top-level package is in ``prefixes`` (all of them if empty)."""
    for name, module in list(sys.modules.items()):
        if isinstance(module, type(sys)) and (not prefixes or name.split(".")[0] in prefixes):
            yield module


def point_clients_at(
    endpoint: str, hf_home: str | Path, monkeypatch: pytest.MonkeyPatch
) -> Callable[[], None]:
    """Point huggingface_hub (and LeRobot / datasets, if loaded) at ``endpoint``, online, with token
    ``hf_test`` and fresh caches under ``hf_home``. Returns a cleanup to call before ``monkeypatch`` undoes
    its patches (the fixture does).

    Why so much: environment variables alone are not enough, because these libraries read them once, at
    import. ``huggingface_hub.constants`` freezes ``ENDPOINT``, the ``/resolve`` URL template, the trusted
    Hub hosts, ``HF_HUB_OFFLINE`` (``tests/conftest.py`` sets it to 1) and the cache paths; some modules
    copy those by name (``from ..constants import HF_HUB_CACHE``; LeRobot's ``HF_LEROBOT_HOME``,
    ``HF_LEROBOT_HUB_CACHE``, ``HF_HOME``; ``datasets.config``); and ``HfApi()`` objects made at import
    keep the endpoint of that moment (``huggingface_hub.hf_api.api``, behind the module-level
    ``upload_file`` & co. that ``card.push_to_hub`` calls). So: set the environment (for
    modules imported later and subprocesses), patch the constants, every loaded copy of them and every
    module-level ``HfApi``, patch ``RepoCard.validate`` (hard-coded URL, see above) and reset the shared
    HTTP client. Modules first imported while patched capture fake values; the cleanup puts the real
    ones back in them too.
    """
    import huggingface_hub.hf_api
    import huggingface_hub.repocard
    from huggingface_hub import constants
    from huggingface_hub.utils import close_session

    hf_home = Path(hf_home)
    hub_cache, lerobot_home = hf_home / "hub", hf_home / "lerobot"
    env_before = dict(os.environ)
    no_proxy = ",".join(
        p for p in (os.environ.get("NO_PROXY") or os.environ.get("no_proxy"), "127.0.0.1,localhost") if p
    )
    for key, value in {
        "HF_ENDPOINT": endpoint,
        "HF_HUB_OFFLINE": "0",
        "HF_DATASETS_OFFLINE": "0",
        "HF_TOKEN": TOKEN,
        "HF_HOME": str(hf_home),
        "HF_HUB_CACHE": str(hub_cache),
        "HF_LEROBOT_HOME": str(lerobot_home),
        "HF_HUB_DISABLE_TELEMETRY": "1",
        "NO_PROXY": no_proxy,
        "no_proxy": no_proxy,
    }.items():
        monkeypatch.setenv(key, value)
    for key in (
        "HUGGING_FACE_HUB_TOKEN",
        "HF_OIDC_RESOURCE",
        "HF_HUB_DISABLE_IMPLICIT_TOKEN",
        "TRANSFORMERS_OFFLINE",
    ):
        monkeypatch.delenv(key, raising=False)

    # huggingface_hub.constants and its by-name copies (in huggingface_hub and LeRobot, which copies HF_HOME).
    original_endpoint, old_home = constants.ENDPOINT, Path(constants.HF_HOME)
    hub_values = {
        "ENDPOINT": endpoint,
        "HUGGINGFACE_CO_URL_TEMPLATE": endpoint + "/{repo_id}/resolve/{revision}/{filename}",
        "HF_URL_HOSTS": constants.HF_URL_HOSTS | {"127.0.0.1"},
        "HF_HUB_OFFLINE": False,
        "HF_HOME": str(hf_home),
        "HF_HUB_CACHE": str(hub_cache),
        "HUGGINGFACE_HUB_CACHE": str(hub_cache),
        "HF_ASSETS_CACHE": str(hf_home / "assets"),
        "HUGGINGFACE_ASSETS_CACHE": str(hf_home / "assets"),
        "HF_XET_CACHE": str(hf_home / "xet"),
        "HF_TOKEN_PATH": str(hf_home / "token"),
        "HF_STORED_TOKENS_PATH": str(hf_home / "stored_tokens"),
        "AGENT_HARNESSES_PATH": str(hf_home / ".agent_harnesses.json"),
        "HF_HUB_DISABLE_IMPLICIT_TOKEN": False,
        "HF_HUB_DISABLE_TELEMETRY": True,
    }
    swaps = [
        _Swap(n, ("huggingface_hub", "lerobot"), getattr(constants, n), v) for n, v in hub_values.items()
    ]
    # LeRobot's and datasets' own copies: originals are what those modules hold, or would compute from the
    # environment we had if they are not imported yet.
    lerobot_consts = sys.modules.get("lerobot.utils.constants")
    lerobot_orig = Path(env_before.get("HF_LEROBOT_HOME", old_home / "lerobot")).expanduser()
    if lerobot_consts is not None:
        lerobot_orig = lerobot_consts.HF_LEROBOT_HOME
    datasets_config = sys.modules.get("datasets.config")
    ds_endpoint = env_before.get("HF_ENDPOINT", "https://huggingface.co")
    ds_offline = constants.HF_HUB_OFFLINE
    if "HF_DATASETS_OFFLINE" in env_before:
        ds_offline = env_before["HF_DATASETS_OFFLINE"].upper() in ("1", "ON", "YES", "TRUE")
    ds_cache = Path(env_before.get("HF_DATASETS_CACHE", old_home / "datasets"))
    if datasets_config is not None:
        ds_endpoint, ds_offline = datasets_config.HF_ENDPOINT, datasets_config.HF_HUB_OFFLINE
        ds_cache = datasets_config.HF_DATASETS_CACHE
    ds_url = "/datasets/{repo_id}/resolve/{revision}/{path}"
    swaps += [
        _Swap("HF_LEROBOT_HOME", ("lerobot",), lerobot_orig, lerobot_home),
        _Swap("HF_LEROBOT_HUB_CACHE", ("lerobot",), lerobot_orig / "hub", lerobot_home / "hub"),
        _Swap("HF_ENDPOINT", ("datasets",), ds_endpoint, endpoint),
        _Swap("HUB_DATASETS_URL", ("datasets",), ds_endpoint + ds_url, endpoint + ds_url),
        _Swap("HF_HUB_OFFLINE", ("datasets",), ds_offline, False),
        _Swap("HF_DATASETS_OFFLINE", ("datasets",), ds_offline, False),
        _Swap("HF_DATASETS_CACHE", ("datasets",), ds_cache, hf_home / "datasets"),
    ]
    swaps = [s for s in swaps if not _same(s.original, s.fake)]
    for swap in swaps:
        for module in _modules(swap.prefixes):
            if _same(vars(module).get(swap.name, _MISSING), swap.original):
                monkeypatch.setattr(module, swap.name, swap.fake)
    # Module-level HfApi() objects keep the endpoint they were made with. type(), not isinstance(): the latter
    # falls back to __class__, which warns on some lazy module attributes (torch.distributed.reduce_op).
    api_class = huggingface_hub.hf_api.HfApi
    for module in _modules(()):
        for value in list(vars(module).values()):
            if issubclass(type(value), api_class) and value.endpoint == original_endpoint:
                monkeypatch.setattr(value, "endpoint", endpoint)
    monkeypatch.setattr(huggingface_hub.repocard.RepoCard, "validate", _validate_card_at_endpoint)
    close_session()  # a fresh shared client, built under this environment

    def cleanup() -> None:
        close_session()  # drop keep-alive connections to the fake
        for swap in swaps:
            for module in _modules(swap.prefixes):
                if _same(vars(module).get(swap.name, _MISSING), swap.fake):
                    setattr(module, swap.name, swap.original)
        for module in _modules(()):
            for value in list(vars(module).values()):
                if issubclass(type(value), api_class) and value.endpoint == endpoint:
                    value.endpoint = original_endpoint

    return cleanup


def _same(a: Any, b: Any) -> bool:
    return type(a) is type(b) and a == b


@pytest.fixture
def fake_hub(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[FakeHub]:
    """A started ``FakeHub`` (repos under ``tmp_path/fake_hub``) with huggingface_hub, LeRobot and
    datasets pointed at it: ``HF_ENDPOINT``, online, ``HF_TOKEN=hf_test``, fresh caches under
    ``tmp_path/hf_home`` (see ``point_clients_at``). Fails the test if the fake itself crashed."""
    hub = FakeHub(tmp_path / "fake_hub").start()
    cleanup = point_clients_at(hub.endpoint, tmp_path / "hf_home", monkeypatch)
    try:
        yield hub
    finally:
        cleanup()
        hub.stop()
    if hub.errors:
        pytest.fail("fake hub internal errors:\n" + "\n".join(hub.errors))
