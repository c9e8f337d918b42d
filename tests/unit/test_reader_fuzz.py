"""Property-based fuzzing of the LeRobot (v3.0, v2.1) and RLDS readers on mutated files.

Each example copies a small generated dataset, damages one of its files (bytes flipped, set, inserted,
deleted or cut off; a JSON value replaced or removed; an RLDS record's payload changed with its CRCs
recomputed, so the Example parser sees it) and reads the whole source, every video frame and image
decoded, in a spawned worker with a time limit (tests/unit/reader_fuzz.py): a decoder may hang. Every
example must either read or raise DatasetError whose message names the dataset's files; any other
exception, or a hang, fails. Example counts are bounded so each test runs in well under a minute.

Structured rounds (issue 28) rewrite what the byte flips rarely reach intact: the episode index (rows
repeated, dropped, renumbered), the tasks (binary, null, non-UTF-8 or surrogate texts; indices renumbered
or repeated) and info.json's structure (nesting thousands deep, path templates with attribute, index or
unknown fields, feature shapes that overflow int64, counts). Where the damage is certain to corrupt what
is read (an episode read twice or never, a task text that is not text), reading must fail, not "ok".
"""

from __future__ import annotations

import json
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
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


def _read_damaged(sandbox: Sandbox, root: Path, rel: str, data: bytes) -> str:
    with tempfile.TemporaryDirectory(prefix="lap-fuzz-") as tmp:
        case = Path(tmp) / root.name
        shutil.copytree(root, case)
        (case / rel).write_bytes(data)
        outcome, detail = sandbox.run(read_source, str(case), timeout_s=TIMEOUT_S)
    event(f"{outcome} ({Path(rel).suffix or rel})")  # pytest --hypothesis-show-statistics shows the mix
    assert outcome in ("ok", "DatasetError"), f"{rel}: {detail}"
    if outcome == "DatasetError":
        assert str(case) in detail, f"{rel}: the message names no file of the dataset: {detail}"
    return outcome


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


# -- structured rounds: the episode index, tasks, info.json ------------------------------------------------

EPISODES_V30 = "meta/episodes/chunk-000/file-000.parquet"


def _dataset(datasets: dict[str, Path], name: str) -> tuple[Path, Path, str]:
    """(source directory, the dataset in it, the dataset's path relative to the source)."""
    inner = "panda__lift/" if name == "v30" else ""  # the v3.0 source is a directory of one dataset
    return datasets[name], datasets[name] / inner, inner


@st.composite
def index_edit(draw: st.DrawFn, num_rows: int) -> tuple[list[int | None], bool]:
    """(for each output row, the input row it copies and the episode_index it gets, or None to keep it), and
    whether the result is certain to be wrong (an episode_index repeated, or one of 0 .. N-1 missing)."""
    rows = list(range(num_rows))
    op = draw(st.sampled_from(["repeat", "drop", "renumber", "swap", "append"]))
    if op == "repeat":  # row j replaced by a copy of row i
        i, j = draw(st.integers(0, num_rows - 1)), draw(st.integers(0, num_rows - 1))
        rows[j] = i
    elif op == "drop":
        del rows[draw(st.integers(0, num_rows - 1))]
    elif op == "append":
        rows.append(draw(st.integers(0, num_rows - 1)))
    pairs = [(r, None) for r in rows]
    if op == "renumber":
        j = draw(st.integers(0, num_rows - 1))
        pairs[j] = (j, draw(st.integers(-3, 2**40)))
    elif op == "swap":  # the two rows trade episode_index (their lengths and files stay): may still read
        i, j = draw(st.integers(0, num_rows - 1)), draw(st.integers(0, num_rows - 1))
        pairs[i], pairs[j] = (i, j), (j, i)
    indices = [r if k is None else k for r, k in pairs]
    return pairs, sorted(indices) != list(range(num_rows))


def _apply_index_edit(rows: list[dict], pairs: list) -> list[dict]:
    return [dict(rows[r]) | ({} if k is None else {"episode_index": k}) for r, k in pairs]


@settings(FUZZ, max_examples=15)
@given(data=st.data(), name=st.sampled_from(["v30", "v21"]))
def test_a_damaged_episode_index_is_never_read_as_if_whole(sandbox, datasets, data, name):
    source, root, inner = _dataset(datasets, name)
    if name == "v30":
        table = pq.read_table(root / EPISODES_V30)
        pairs, wrong = data.draw(index_edit(table.num_rows))
        rows = _apply_index_edit(table.to_pylist(), pairs)
        rel, sink = EPISODES_V30, pa.BufferOutputStream()
        pq.write_table(pa.Table.from_pylist(rows, schema=table.schema), sink)
        content = sink.getvalue().to_pybytes()
    else:
        rel = "meta/episodes.jsonl"
        lines = [json.loads(line) for line in (root / rel).read_text().splitlines()]
        pairs, wrong = data.draw(index_edit(len(lines)))
        content = "".join(json.dumps(r) + "\n" for r in _apply_index_edit(lines, pairs)).encode()
    outcome = _read_damaged(sandbox, source, inner + rel, content)
    assert not (wrong and outcome == "ok"), f"{name}: {pairs}: an episode read twice or never, without an error"


TASK_TEXTS = st.one_of(
    st.text(max_size=12),
    st.text(st.characters(categories=["Cs"]), min_size=1, max_size=2),  # lone surrogates (jsonl only)
    st.binary(max_size=8),  # bytes: not text (v2.1 as a list of ints, v3.0 as a binary column or raw UTF-8)
    st.none(),
)


def _is_text(value: object) -> bool:
    return isinstance(value, str) and not re.search("[\ud800-\udfff]", value)


@settings(FUZZ, max_examples=20)
@given(data=st.data(), name=st.sampled_from(["v30", "v21"]))
def test_damaged_tasks_are_errors_or_read(sandbox, datasets, data, name):
    source, root, inner = _dataset(datasets, name)
    num = len(pq.read_table(root / "meta/tasks.parquet")) if name == "v30" else 2
    indices = data.draw(st.one_of(st.permutations(range(num)), st.lists(st.integers(-1, num + 1), min_size=num,
                                                                        max_size=num)))  # fmt: skip
    original = _task_texts(root, name)
    texts = data.draw(st.one_of(st.just(original), st.lists(TASK_TEXTS, min_size=num, max_size=num)))
    wrong = sorted(indices) != list(range(num)) or not all(_is_text(t) for t in texts)  # v2.1; v3.0 below
    if name == "v30":
        column, wrong = _task_column(data, texts, sorted(indices) != list(range(num)))
        rel, sink = "meta/tasks.parquet", pa.BufferOutputStream()
        pq.write_table(pa.table({"task_index": pa.array(indices, pa.int64()), "task": column}), sink)
        content = sink.getvalue().to_pybytes()
    else:
        rel = "meta/tasks.jsonl"
        tasks = [list(t) if isinstance(t, bytes) else t for t in texts]  # bytes: a list of ints in JSON
        rows = [{"task_index": i, "task": t} for i, t in zip(indices, tasks, strict=True)]
        content = "".join(json.dumps(r) + "\n" for r in rows).encode()
    outcome = _read_damaged(sandbox, source, inner + rel, content)
    assert not (wrong and outcome == "ok"), f"{name}: tasks {indices} {texts!r}: read without an error"


def _task_texts(root: Path, name: str) -> list[str]:
    if name == "v30":
        return pq.read_table(root / "meta/tasks.parquet").column("__index_level_0__").to_pylist()
    return [json.loads(line)["task"] for line in (root / "meta/tasks.jsonl").read_text().splitlines()]


def _task_column(data: st.DataObject, texts: list, wrong: bool) -> tuple[pa.Array, bool]:
    """tasks.parquet's task column of `texts` (parquet cannot hold surrogates: they become U+FFFD) and whether
    reading it must fail."""
    if all(isinstance(t, bytes | None) for t in texts):
        if data.draw(st.booleans()):
            return pa.array(texts, pa.binary()), True  # a binary column is never task text
        unchecked = pa.array(texts, pa.binary()).view(pa.string())
        return unchecked, wrong or not all(t is not None and _utf8(t) for t in texts)
    texts = [t.decode("latin-1") if isinstance(t, bytes) else t for t in texts]
    texts = [t.encode("utf-8", "replace").decode() if isinstance(t, str) else t for t in texts]
    return pa.array(texts, pa.string()), wrong or None in texts


def _utf8(data: bytes) -> bool:
    try:
        data.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return True


TEMPLATE_FIELDS = st.sampled_from(["chunk_index", "file_index", "episode_index", "episode_chunk", "video_key",
                                   "chunk_index.real", "file_index[0]", "", "0", "nope", "chunk_index!r"])  # fmt: skip
FORMAT_SPECS = st.sampled_from(["", ":03d", ":zz", ":>{file_index}", ":.2f", ":s", ":_^9"])
HUGE = st.sampled_from([2**62 + 1, 2**63, 2**64 + 3, 10**18, -1, 0])


@st.composite
def info_edit(draw: st.DrawFn, info: dict) -> str:
    """info.json as text, one structural field rewritten (the result need not be writable by json.dumps)."""
    info = json.loads(json.dumps(info))
    op = draw(st.sampled_from(["deep", "template", "shape", "count"]))
    if op == "template":
        key = draw(st.sampled_from(["data_path", "video_path"]))
        parts = draw(st.lists(st.tuples(TEMPLATE_FIELDS, FORMAT_SPECS), min_size=1, max_size=3))
        info[key] = "/".join("{" + name + spec + "}" for name, spec in parts) + ".parquet"
    elif op == "shape":
        name = draw(st.sampled_from(sorted(info["features"])))
        shape = list(info["features"][name]["shape"])
        shape[draw(st.integers(0, len(shape) - 1))] = draw(HUGE)
        info["features"][name]["shape"] = shape + draw(st.sampled_from([[], [4], [2**62 + 1]]))
    elif op == "count":
        key = draw(st.sampled_from(["total_episodes", "total_frames", "total_tasks", "chunks_size"]))
        info[key] = draw(st.one_of(HUGE, st.integers(0, 5)))
    else:  # a field nested `depth` arrays or objects deep: the text is built, json.dumps would recurse
        key = draw(st.sampled_from(["features", "splits", "robot_type", "data_path"]))
        depth = draw(st.sampled_from([63, 65, 2_000, 100_000]))  # the limit is 64; the parser's ~1000
        opener, closer = draw(st.sampled_from([("[", "]"), ('{"a": ', "}")]))
        info[key] = "@@DEEP@@"
        return json.dumps(info).replace('"@@DEEP@@"', opener * depth + "1" + closer * depth)
    return json.dumps(info)


@settings(FUZZ, max_examples=25)
@given(data=st.data(), name=st.sampled_from(["v30", "v21"]))
def test_structurally_damaged_info_json_is_an_error_or_reads(sandbox, datasets, data, name):
    source, root, inner = _dataset(datasets, name)
    text = data.draw(info_edit(json.loads((root / "meta/info.json").read_text())))
    _read_damaged(sandbox, source, inner + "meta/info.json", text.encode())
