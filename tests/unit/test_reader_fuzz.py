"""Property-based fuzzing of the LeRobot (v3.0, v2.1) and RLDS readers on mutated files.

Each example copies a small generated dataset, damages one of its files (bytes flipped, set, inserted,
deleted or cut off; a JSON value replaced or removed; an RLDS record's payload changed with its CRCs
recomputed, so the Example parser sees it) and reads the whole source, every video frame and image
decoded, in a spawned worker with a time limit (tests/unit/reader_fuzz.py): a decoder may hang. Every
example must either read or raise DatasetError whose message names the dataset's files; any other
exception, or a hang, fails. Example counts are bounded so each test runs in well under a minute.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from lap.data.readers.tfexample import frame_record, iter_records
from lap.data.writers.rlds import write_rlds_dataset
from lap.data.writers.synthetic import write_sim_like_dataset
from tests.helpers.lerobot import make_episode, write_v21
from tests.helpers.reader_fuzz import Sandbox, read_source
from tests.helpers.rlds import DROID_FEATURES, FLAT_FEATURES, droid_episode, flat_episode

TIMEOUT_S = 60.0  # a whole tiny dataset reads in well under a second; the machine is shared
FUZZ = settings(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@pytest.fixture(scope="module")
def sandbox():
    box = Sandbox()
    yield box
    box.close()


@pytest.fixture(scope="module")
def datasets(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("reader_fuzz")
    write_sim_like_dataset(root / "v30" / "panda__lift", embodiment="panda", num_episodes=2, steps=(4, 5),
                           image_size=(16, 16))  # fmt: skip
    write_v21(root / "v21", [make_episode(3, 0), make_episode(4, 1)], ["open the drawer", "close the drawer"])
    rng = np.random.default_rng(0)
    write_rlds_dataset(root / "flat", name="flat", features=FLAT_FEATURES,
                       splits={"train": [[flat_episode(rng, 3, 0)], [flat_episode(rng, 2, 1)]]})  # fmt: skip
    write_rlds_dataset(root / "droid", name="droid", features=DROID_FEATURES,
                       splits={"train": [[droid_episode(rng, 3, 0), droid_episode(rng, 2, 1)]]})  # fmt: skip
    return {name: root / name for name in ("v30", "v21", "flat", "droid")}


def _files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


# -- mutations ---------------------------------------------------------------------------------------


@st.composite
def byte_mutation(draw: st.DrawFn, data: bytes) -> bytes:
    out = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, max(len(out) - 1, 0)))
        op = draw(st.sampled_from(["set", "flip", "insert", "delete", "truncate", "zero_tail"]))
        if op == "set" and out:
            out[i : i + 4] = draw(st.binary(min_size=1, max_size=4))
        elif op == "flip" and out:
            out[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "insert":
            out[i:i] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete":
            del out[i : i + draw(st.integers(1, 64))]
        elif op == "truncate":
            del out[i:]
        elif op == "zero_tail":
            out[i:] = bytes(len(out) - i)
    return bytes(out)


JSON_VALUES = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-(2**40), 2**40), st.floats(), st.text(max_size=12)),
    lambda inner: st.one_of(st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=8), inner, max_size=3)),
    max_leaves=5,
)


def _paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key path into a parsed JSON document (the document itself is the empty path)."""
    out = [prefix]
    children = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for key, child in children:
        out += _paths(child, (*prefix, key))
    return out


@st.composite
def json_mutation(draw: st.DrawFn, doc: Any) -> Any:
    paths = _paths(doc)
    path = draw(st.sampled_from(paths[1:] or paths))
    if not path:
        return draw(JSON_VALUES)
    parent = doc
    for key in path[:-1]:
        parent = parent[key]
    if isinstance(parent, dict) and draw(st.booleans()):
        del parent[path[-1]]
    else:
        parent[path[-1]] = draw(JSON_VALUES)
    return doc


@st.composite
def mutated_file(draw: st.DrawFn, root: Path) -> tuple[str, bytes]:
    """(relative path, new content) of one damaged file of the dataset at root."""
    rel = draw(st.sampled_from(_files(root)))
    data = (root / rel).read_bytes()
    if rel.endswith(".json") and draw(st.booleans()):
        return rel, json.dumps(draw(json_mutation(json.loads(data)))).encode()
    if rel.endswith(".jsonl") and draw(st.booleans()):
        lines = data.decode().splitlines()
        n = draw(st.integers(0, len(lines) - 1))
        lines[n] = json.dumps(draw(json_mutation(json.loads(lines[n]))))
        return rel, "\n".join(lines).encode()
    if ".tfrecord" in rel and draw(st.booleans()):  # a damaged payload inside intact framing
        records = list(iter_records(root / rel))
        n = draw(st.integers(0, len(records) - 1))
        records[n] = draw(byte_mutation(records[n]))
        return rel, b"".join(frame_record(r) for r in records)
    return rel, draw(byte_mutation(data))


def _read_damaged(sandbox: Sandbox, root: Path, rel: str, data: bytes) -> None:
    with tempfile.TemporaryDirectory(prefix="lap-fuzz-") as tmp:
        case = Path(tmp) / root.name
        shutil.copytree(root, case)
        (case / rel).write_bytes(data)
        outcome, detail = sandbox.run(read_source, str(case), timeout_s=TIMEOUT_S)
    event(f"{outcome} ({Path(rel).suffix or rel})")  # pytest --hypothesis-show-statistics shows the mix
    assert outcome in ("ok", "DatasetError"), f"{rel}: {detail}"
    if outcome == "DatasetError":
        assert str(case) in detail, f"{rel}: the message names no file of the dataset: {detail}"


def test_the_undamaged_datasets_read(sandbox, datasets):
    for root in datasets.values():
        outcome, detail = sandbox.run(read_source, str(root), timeout_s=TIMEOUT_S)
        assert outcome == "ok", detail


@settings(FUZZ, max_examples=40)
@given(data=st.data())
def test_lerobot_v30_reader_on_damaged_files(sandbox, datasets, data):
    root = datasets["v30"]
    _read_damaged(sandbox, root, *data.draw(mutated_file(root)))


@settings(FUZZ, max_examples=25)
@given(data=st.data())
def test_lerobot_v21_reader_on_damaged_files(sandbox, datasets, data):
    root = datasets["v21"]
    _read_damaged(sandbox, root, *data.draw(mutated_file(root)))


@settings(FUZZ, max_examples=40)
@given(data=st.data(), name=st.sampled_from(["flat", "droid"]))
def test_rlds_reader_on_damaged_files(sandbox, datasets, data, name):
    root = datasets[name]
    _read_damaged(sandbox, root, *data.draw(mutated_file(root)))
