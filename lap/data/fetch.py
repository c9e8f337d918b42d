"""Mirror dataset sources (local paths, gs://, s3://, hf://, any fsspec URL) into the data directory.

Transfers are resumable (a `.partial` file continues where it stopped) and checksummed: every file's
SHA-256 is computed while it streams, and verified against the remote's own checksum where the
filesystem reports one (GCS md5/crc32c, S3 single-part ETag md5, Hugging Face LFS sha256 or git blob
sha1). A file already present with the remote size and the expected checksum is not transferred
again. The manifest records files, bytes, checksums and episode counts per source.
"""

from __future__ import annotations

import base64
import dataclasses
import fnmatch
import hashlib
import json
import logging
import os
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import fsspec
import google_crc32c
from tqdm import tqdm

from lap.data.config import FetchConfig, FetchSource
from lap.data.readers import rlds
from lap.data.readers.lerobot import LeRobotDataset
from lap.data.readers.sources import detect_format, lerobot_roots
from lap.files import atomic_write_json, timings_path

logger = logging.getLogger(__name__)


class FetchError(ValueError):
    """A source cannot be mirrored; the message names the source, the file and what went wrong."""


@dataclasses.dataclass(frozen=True)
class RemoteFile:
    path: str  # full path on the remote filesystem
    rel: str  # path relative to the source root, "/"-separated
    size: int
    checksums: dict[str, str]  # algorithm -> expected hex digest, as far as the remote reports them
    stamp: str | None  # the remote's version marker (mtime, ETag, ...): a change means new content


class _Crc32c:
    def __init__(self) -> None:
        self._crc = 0

    def update(self, data: bytes) -> None:
        self._crc = google_crc32c.extend(self._crc, data)

    def hexdigest(self) -> str:
        return f"{self._crc:08x}"


class _GitBlobSha1:
    """git's blob id: sha1 of "blob <size>\\0" + content (what the Hub reports for non-LFS files)."""

    def __init__(self, size: int) -> None:
        self._h = hashlib.sha1(f"blob {size}\0".encode())

    def update(self, data: bytes) -> None:
        self._h.update(data)

    def hexdigest(self) -> str:
        return self._h.hexdigest()


def _b64_hex(value: str) -> str:
    return base64.b64decode(value).hex()


def remote_checksums(info: dict[str, Any]) -> dict[str, str]:
    """The checksums an fsspec `info()` entry carries, as hex digests by algorithm."""
    out: dict[str, str] = {}
    if isinstance(info.get("md5Hash"), str):  # gcsfs
        out["md5"] = _b64_hex(info["md5Hash"])
    if isinstance(info.get("crc32c"), str):  # gcsfs: base64 of the big-endian CRC
        out["crc32c"] = _b64_hex(info["crc32c"])
    etag = info.get("ETag") or info.get("etag")
    if isinstance(etag, str) and "-" not in etag.strip('"') and len(etag.strip('"')) == 32:  # s3fs single-part
        out["md5"] = etag.strip('"').lower()
    lfs = info.get("lfs")
    if isinstance(lfs, dict) and isinstance(lfs.get("sha256"), str):  # huggingface_hub
        out["sha256"] = lfs["sha256"]
    elif isinstance(info.get("blob_id"), str):
        out["git-sha1"] = info["blob_id"]
    if isinstance(info.get("sha256"), str):
        out["sha256"] = info["sha256"]
    return out


_STAMP_KEYS = ("ETag", "etag", "generation", "LastModified", "last_modified", "updated", "mtime", "created")


def remote_stamp(info: dict[str, Any]) -> str | None:
    """The first version marker an fsspec `info()` entry carries, as a string."""
    return next((f"{k}={info[k]}" for k in _STAMP_KEYS if info.get(k) is not None), None)


def _hashers(size: int, algorithms: Iterable[str]) -> dict[str, Any]:
    factories: dict[str, Callable[[], Any]] = {
        "sha256": hashlib.sha256,
        "md5": hashlib.md5,
        "crc32c": _Crc32c,
        "git-sha1": lambda: _GitBlobSha1(size),
    }
    return {name: factories[name]() for name in {"sha256", *algorithms}}


def list_remote(fs: fsspec.AbstractFileSystem, root: str, include: tuple[str, ...]) -> list[RemoteFile]:
    """Files under `root` (or `root` itself) whose relative path matches an include pattern."""
    root = root.rstrip("/")
    if not fs.exists(root):
        raise FileNotFoundError(f"{root} does not exist")
    if fs.isfile(root):
        infos = {root: fs.info(root)}
        base = root.rsplit("/", 1)[0]
    else:
        infos = fs.find(root, detail=True)
        base = root
    files = []
    for path, info in sorted(infos.items()):
        if info.get("type", "file") != "file":
            continue
        rel = path[len(base) :].lstrip("/")
        if any(fnmatch.fnmatch(rel, pattern) for pattern in include):
            files.append(RemoteFile(path, rel, int(info["size"]), remote_checksums(info), remote_stamp(info)))
    return files


def _digests(path: Path, size: int, algorithms: Iterable[str], chunk: int) -> dict[str, str]:
    hashers = _hashers(size, algorithms)
    with open(path, "rb") as f:
        while block := f.read(chunk):
            for h in hashers.values():
                h.update(block)
    return {name: h.hexdigest() for name, h in hashers.items()}


def _transfer(fs, remote: RemoteFile, final: Path, chunk: int, bar: tqdm, verify: bool) -> tuple[str, str]:
    """Stream one file into `final` (resuming a `.partial`); returns (sha256, status)."""
    partial = final.with_name(final.name + ".partial")
    final.parent.mkdir(parents=True, exist_ok=True)
    offset = partial.stat().st_size if partial.exists() else 0
    if offset > remote.size:
        partial.unlink()
        offset = 0
    hashers = _hashers(remote.size, remote.checksums if verify else ())
    if offset:
        with open(partial, "rb") as f:
            while block := f.read(chunk):
                for h in hashers.values():
                    h.update(block)
        bar.update(offset)
    with fs.open(remote.path, "rb") as src, open(partial, "ab") as dst:
        src.seek(offset)
        while block := src.read(chunk):
            dst.write(block)
            for h in hashers.values():
                h.update(block)
            bar.update(len(block))
    got = partial.stat().st_size
    if got != remote.size:
        raise FetchError(f"{remote.path}: transferred {got} bytes, the remote reports {remote.size}")
    digests = {name: h.hexdigest() for name, h in hashers.items()}
    for name, expected in remote.checksums.items() if verify else ():
        if digests[name] != expected.lower():
            partial.unlink()
            raise FetchError(f"{remote.path}: {name} mismatch: got {digests[name]}, the remote reports {expected}")
    os.replace(partial, final)
    return digests["sha256"], "resumed" if offset else "downloaded"


def _unchanged(final: Path, remote: RemoteFile, prior: dict[str, Any] | None, cfg: FetchConfig) -> str | None:
    """The sha256 of a local copy that needs no transfer (remote size and expected checksums), else None.

    Expected: the remote's own checksums and the sha256 the previous manifest recorded (unless the
    remote's version stamp changed since). With neither (files put there by hand before a first run)
    the size alone decides and the sha256 is recorded.
    """
    if not final.is_file() or final.stat().st_size != remote.size:
        return None
    if prior is not None and prior.get("remote_stamp") != remote.stamp:
        return None
    if prior is not None and not cfg.rehash_existing and prior.get("bytes") == remote.size:
        return prior["sha256"]
    digests = _digests(final, remote.size, remote.checksums, int(cfg.chunk_mb * 2**20))
    expected = dict(remote.checksums)
    if prior is not None and prior.get("bytes") == remote.size:
        expected.setdefault("sha256", prior["sha256"])
    if any(digests[name] != value.lower() for name, value in expected.items()):
        return None
    return digests["sha256"]


def episode_counts(dest: Path) -> dict[str, int] | None:
    """Episodes per split in a mirrored source (RLDS: present shards' shardLengths; LeRobot: info.json)."""
    try:
        fmt = detect_format(dest)
    except ValueError:
        return None
    counts: dict[str, int] = {}
    if fmt == "rlds":
        for split in rlds.split_names(dest):
            counts[split] = sum(s.num_episodes for s in rlds.list_shards(dest, split) if s.path.is_file())
        return counts
    for root in lerobot_roots(dest):
        for split, span in (LeRobotDataset(root).info.get("splits") or {}).items():
            lo, _, hi = str(span).partition(":")
            counts[split] = counts.get(split, 0) + int(hi) - int(lo)
    return counts


def _load_prior(path: Path) -> dict[str, dict[str, dict[str, Any]]]:
    if not path.is_file():
        return {}
    try:
        old = json.loads(path.read_text())
    except json.JSONDecodeError:
        logger.warning("%s: unreadable previous manifest; every file is checked again", path)
        return {}
    return {s["name"]: {f["path"]: f for f in s.get("files", [])} for s in old.get("sources", [])}


def _file_entry(remote: RemoteFile, sha256: str, status: str) -> dict[str, Any]:
    return {"path": remote.rel, "bytes": remote.size, "sha256": sha256, "status": status, "remote_stamp": remote.stamp}


def fetch_source(source: FetchSource, cfg: FetchConfig, prior: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Mirror one source into `cfg.data_dir/<name>`; returns its manifest entry."""
    dest = Path(cfg.data_dir) / source.name
    try:
        fs, root = fsspec.core.url_to_fs(source.url, **source.storage_options)
        files = list_remote(fs, root, source.include)
    except (ImportError, FileNotFoundError, OSError, ValueError) as exc:
        raise FetchError(f"fetch source {source.name!r} ({source.url}): {type(exc).__name__}: {exc}") from None
    if not files:
        raise FetchError(f"fetch source {source.name!r} ({source.url}): no file matches include {list(source.include)}")
    chunk = int(cfg.chunk_mb * 2**20)
    entries, todo = [], []
    for remote in files:
        sha = _unchanged(dest / remote.rel, remote, prior.get(remote.rel), cfg)
        if sha is None:
            todo.append(remote)
        else:
            entries.append(_file_entry(remote, sha, "unchanged"))
    total = sum(r.size for r in todo)
    with tqdm(total=total, unit="B", unit_scale=True, desc=source.name, disable=not cfg.progress) as bar:
        for remote in todo:
            sha, status = _transfer_with_retries(fs, remote, dest / remote.rel, chunk, bar, cfg)
            entries.append(_file_entry(remote, sha, status))
    entries.sort(key=lambda e: e["path"])
    logger.info("%s: %d files (%d transferred, %.1f MB)", source.name, len(entries), len(todo), total / 2**20)
    return {
        "name": source.name,
        "url": source.url,
        "dest": str(dest),
        "entry": source.entry,
        "num_files": len(entries),
        "bytes": sum(e["bytes"] for e in entries),
        "bytes_transferred": total,
        "episodes": episode_counts(dest),
        "files": entries,
    }


def _transfer_with_retries(fs, remote: RemoteFile, final: Path, chunk: int, bar: tqdm, cfg: FetchConfig):
    for attempt in range(cfg.retries + 1):
        try:
            return _transfer(fs, remote, final, chunk, bar, cfg.verify_remote_checksums)
        except (OSError, TimeoutError) as exc:  # transient: the next attempt resumes the .partial file
            if attempt == cfg.retries:
                raise FetchError(f"{remote.path}: failed after {cfg.retries + 1} attempts: {exc}") from None
            logger.warning("%s: %s; retrying (%d/%d)", remote.path, exc, attempt + 1, cfg.retries)
    raise AssertionError("unreachable")


def run_fetch(cfg: FetchConfig) -> dict[str, Any]:
    """Mirror every source of `cfg` and write the manifest; returns it."""
    start = time.time()
    manifest_path = Path(cfg.manifest)
    prior = _load_prior(manifest_path)
    Path(cfg.data_dir).mkdir(parents=True, exist_ok=True)  # the stage's output, empty when nothing is fetched
    sources = [fetch_source(s, cfg, prior.get(s.name, {})) for s in cfg.all_sources]
    activity = {  # what this run did, beside the manifest: a fetch that brings nothing new keeps the manifest's bytes
        "seconds": round(time.time() - start, 3),
        "bytes_transferred": sum(s.pop("bytes_transferred") for s in sources),
        "files": {s["name"]: {f["path"]: f.pop("status") for f in s["files"]} for s in sources},
    }
    manifest = {
        "data_dir": cfg.data_dir,
        "num_sources": len(sources),
        "num_files": sum(s["num_files"] for s in sources),
        "bytes": sum(s["bytes"] for s in sources),
        "sources": sources,
    }
    manifest_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = manifest_path.with_name(manifest_path.name + ".partial")
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    os.replace(tmp, manifest_path)
    atomic_write_json(timings_path(manifest_path.parent), activity)  # outputs/fetch -> outputs/fetch_metrics.json
    return manifest | activity


def summarize(manifest: dict[str, Any], manifest_path: str) -> str:
    mb, moved = manifest["bytes"] / 2**20, manifest["bytes_transferred"] / 2**20
    return (
        f"fetch: {manifest['num_sources']} sources, {manifest['num_files']} files, {mb:.1f} MB "
        f"({moved:.1f} MB transferred) in {manifest['seconds']:.1f} s -> {manifest_path}"
    )
