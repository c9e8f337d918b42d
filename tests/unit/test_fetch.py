"""The fetch stage: mirroring through fsspec's local and in-memory filesystems, resuming, checksums,
episode counts in the manifest, and the default params that fetch nothing."""

from __future__ import annotations

import base64
import hashlib
import io
import json
import uuid

import fsspec
import google_crc32c
import numpy as np
import pytest
import yaml
from fsspec.implementations.memory import MemoryFileSystem

from lap.config import ConfigError, FetchConfig, FetchSource, Params, validate_params
from lap.data.fetch import FetchError, remote_checksums, run_fetch
from lap.data.writers import rlds as rlds_writer
from pipelines import fetch as stage
from tests.helpers import rlds as fx


def _rlds_source(root):
    rng = np.random.default_rng(0)
    shards = [[fx.flat_episode(rng, 3, i) for i in range(2)], [fx.flat_episode(rng, 2, 5)]]
    rlds_writer.write_rlds_dataset(
        root, name="demo", features=fx.FLAT_FEATURES, splits={"train": shards, "val": [[fx.flat_episode(rng, 2, 9)]]}
    )
    return root


ACTIVITY = ("seconds", "bytes_transferred", "files")
"""What run_fetch returns beside the manifest (written to <manifest dir>_metrics.json, not into the manifest)."""


def _cfg(tmp_path, *sources, **kw) -> FetchConfig:
    return FetchConfig(
        data_dir=str(tmp_path / "data"),
        manifest=str(tmp_path / "out" / "manifest.json"),
        sources=sources,
        progress=False,
        **kw,
    )


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def test_default_params_fetch_nothing_and_still_write_the_manifest(tmp_path, monkeypatch):
    params = Params().model_dump(mode="json")
    params["fetch"]["manifest"] = str(tmp_path / "manifest.json")
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    assert stage.main(["--params", str(tmp_path / "params.yaml")]) == 0
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["num_sources"] == 0 and manifest["sources"] == [] and manifest["bytes"] == 0


def test_local_source_is_mirrored_with_checksums_and_episode_counts(tmp_path):
    src = _rlds_source(tmp_path / "src" / "demo" / "0.1.0")
    cfg = _cfg(
        tmp_path, FetchSource(name="demo", url=str(src), entry="austin_buds_dataset_converted_externally_to_rlds")
    )
    manifest = run_fetch(cfg)
    (entry,) = manifest["sources"]
    assert entry["episodes"] == {"train": 3, "val": 1} and entry["num_files"] == 5
    for f in entry["files"]:
        data = (src / f["path"]).read_bytes()
        assert (tmp_path / "data" / "demo" / f["path"]).read_bytes() == data
        assert f["sha256"] == _sha(data) and f["bytes"] == len(data)
        assert manifest["files"]["demo"][f["path"]] == "downloaded"
    written = (tmp_path / "out" / "manifest.json").read_bytes()
    assert json.loads(written) == {k: v for k, v in manifest.items() if k not in ACTIVITY}
    activity = json.loads((tmp_path / "out_metrics.json").read_text())  # what the run did, beside the manifest
    assert activity["bytes_transferred"] == sum(f["bytes"] for f in entry["files"]) and activity["seconds"] >= 0
    again = run_fetch(cfg)  # nothing changed: nothing transferred, and the manifest keeps its bytes (DVC's hash)
    assert again["bytes_transferred"] == 0 and set(again["files"]["demo"].values()) == {"unchanged"}
    assert (tmp_path / "out" / "manifest.json").read_bytes() == written
    # A remote file that changed (same size) is transferred again: its sha256 no longer matches.
    shard = src / "demo-val.tfrecord-00000-of-00001"
    data = bytearray(shard.read_bytes())
    data[-1] ^= 0xFF
    shard.write_bytes(bytes(data))
    third = run_fetch(cfg)
    (changed,) = [f for f in third["sources"][0]["files"] if third["files"]["demo"][f["path"]] != "unchanged"]
    assert changed["path"] == shard.name and changed["sha256"] == _sha(bytes(data))


def test_memory_filesystem_source_with_include_patterns(tmp_path):
    fs = fsspec.filesystem("memory")
    base = f"/lap-{uuid.uuid4().hex}/fractal/0.1.0"
    src = _rlds_source(tmp_path / "src")
    for path in src.iterdir():
        fs.pipe(f"{base}/{path.name}", path.read_bytes())
    include = ("*.json", "*-train.tfrecord-00000-of-*")
    manifest = run_fetch(_cfg(tmp_path, FetchSource(name="fractal", url=f"memory://{base}", include=include)))
    (entry,) = manifest["sources"]
    assert [f["path"] for f in entry["files"]] == [
        "dataset_info.json",
        "demo-train.tfrecord-00000-of-00002",
        "features.json",
    ]
    assert entry["episodes"] == {"train": 2, "val": 0}  # only the mirrored shard is counted
    fs.rm(base, recursive=True)


class _ChecksummedMemory(MemoryFileSystem):
    """The in-memory filesystem, listing GCS-style checksums with each file as gcsfs does."""

    protocol = "lapgcs"
    corrupt_md5 = False

    @classmethod
    def _strip_protocol(cls, path):
        return super()._strip_protocol(path.removeprefix("lapgcs://"))

    def find(self, path, maxdepth=None, withdirs=False, detail=False, **kwargs):
        out = super().find(path, maxdepth=maxdepth, withdirs=withdirs, detail=detail, **kwargs)
        return {k: self._with_checksums(v) for k, v in out.items()} if detail else out

    def info(self, path, **kwargs):
        return self._with_checksums(dict(super().info(path, **kwargs)))

    def _with_checksums(self, entry):
        entry = dict(entry)
        if entry["type"] == "file":
            data = self.cat_file(entry["name"])
            md5 = hashlib.md5(data).digest() if not self.corrupt_md5 else b"\0" * 16
            entry["md5Hash"] = base64.b64encode(md5).decode()
            entry["crc32c"] = base64.b64encode(google_crc32c.value(data).to_bytes(4, "big")).decode()
        return entry


def test_transfers_are_verified_against_the_remote_checksums(tmp_path):
    fsspec.register_implementation("lapgcs", _ChecksummedMemory, clobber=True)
    base = f"/lap-{uuid.uuid4().hex}"
    payload = np.random.default_rng(0).bytes(100_000)
    _ChecksummedMemory().pipe(f"{base}/blob.bin", payload)
    info = _ChecksummedMemory().info(f"{base}/blob.bin")
    assert remote_checksums(info) == {
        "md5": hashlib.md5(payload).hexdigest(),
        "crc32c": f"{google_crc32c.value(payload):08x}",
    }
    source = FetchSource(name="blob", url=f"lapgcs://{base}")
    (entry,) = run_fetch(_cfg(tmp_path, source, chunk_mb=0.01))["sources"]
    assert entry["files"][0]["sha256"] == _sha(payload)
    _ChecksummedMemory.corrupt_md5 = True
    try:
        with pytest.raises(FetchError, match=r"blob.bin: md5 mismatch"):
            run_fetch(_cfg(tmp_path / "again", source))
        assert not (tmp_path / "again" / "data" / "blob" / "blob.bin").exists()
    finally:
        _ChecksummedMemory.corrupt_md5 = False
    assert remote_checksums({"ETag": '"d41d8cd98f00b204e9800998ecf8427e"'}) == {
        "md5": "d41d8cd98f00b204e9800998ecf8427e"
    }
    assert remote_checksums({"ETag": '"abc-3"'}) == {}  # multipart: not an md5
    assert remote_checksums({"lfs": {"sha256": "ab" * 32}}) == {"sha256": "ab" * 32}


class _FlakyMemory(MemoryFileSystem):
    """Reads fail once after `fail_after` bytes, like a dropped connection."""

    protocol = "lapflaky"
    fail_after: int | None = None

    @classmethod
    def _strip_protocol(cls, path):
        return super()._strip_protocol(path.removeprefix("lapflaky://"))

    def _open(self, path, mode="rb", **kwargs):
        f = super()._open(path, mode, **kwargs)
        limit, type(self).fail_after = type(self).fail_after, None
        if limit is None:
            return f
        data = f.read()

        class Dropping(io.BytesIO):
            def read(self, n=-1):
                if self.tell() >= limit:
                    raise ConnectionResetError("connection dropped")
                return super().read(min(n, limit - self.tell()) if n >= 0 else limit - self.tell())

        return Dropping(data)


def test_an_interrupted_transfer_resumes_from_the_partial_file(tmp_path):
    fsspec.register_implementation("lapflaky", _FlakyMemory, clobber=True)
    base = f"/lap-{uuid.uuid4().hex}"
    payload = np.random.default_rng(1).bytes(50_000)
    _FlakyMemory().pipe(f"{base}/shard.tfrecord", payload)
    source = FetchSource(name="flaky", url=f"lapflaky://{base}")
    _FlakyMemory.fail_after = 20_000
    with pytest.raises(FetchError, match="failed after 1 attempts: connection dropped"):
        run_fetch(_cfg(tmp_path, source, retries=0, chunk_mb=0.001))
    partial = tmp_path / "data" / "flaky" / "shard.tfrecord.partial"
    assert partial.stat().st_size == 20_000
    done = run_fetch(_cfg(tmp_path, source))
    (f,) = done["sources"][0]["files"]
    assert done["files"]["flaky"][f["path"]] == "resumed" and f["sha256"] == _sha(payload) and not partial.exists()
    _FlakyMemory.fail_after = 30_000  # with retries the same run resumes by itself
    done = run_fetch(_cfg(tmp_path / "retry", source, retries=2, chunk_mb=0.001))
    assert done["files"]["flaky"]["shard.tfrecord"] == "resumed"
    assert (tmp_path / "retry" / "data" / "flaky" / "shard.tfrecord").read_bytes() == payload


def test_bad_sources_are_clear_errors(tmp_path):
    with pytest.raises(FetchError, match=r"fetch source 'gone' \(.*missing\): FileNotFoundError"):
        run_fetch(_cfg(tmp_path, FetchSource(name="gone", url=str(tmp_path / "missing"))))
    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "a.txt").write_text("x")
    with pytest.raises(FetchError, match=r"no file matches include \['\*.json'\]"):
        run_fetch(_cfg(tmp_path, FetchSource(name="a", url=str(tmp_path / "src"), include=("*.json",))))
    with pytest.raises(ConfigError, match="fetch.sources: source names must be unique"):
        validate_params({"fetch": {"sources": [{"name": "a", "url": "x"}, {"name": "a", "url": "y"}]}})
    with pytest.raises(ConfigError, match=r"fetch.sources.0.name"):
        validate_params({"fetch": {"sources": [{"name": "../etc", "url": "x"}]}})


def test_lap_fetch_runs_the_stage(tmp_path):
    from click.testing import CliRunner

    from lap.cli import main

    src = _rlds_source(tmp_path / "src")
    params = Params().model_dump(mode="json")
    params["fetch"].update(
        data_dir=str(tmp_path / "data"), manifest=str(tmp_path / "m.json"), progress=False,
        sources=[{"name": "demo", "url": str(src), "include": ["*.json"]}],
    )  # fmt: skip
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    result = CliRunner().invoke(main, ["fetch", "--params", str(tmp_path / "params.yaml")])
    assert result.exit_code == 0, result.output
    assert "fetch: 1 sources, 2 files" in result.output
    assert sorted(p.name for p in (tmp_path / "data" / "demo").iterdir()) == ["dataset_info.json", "features.json"]
