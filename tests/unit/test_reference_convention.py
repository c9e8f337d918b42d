"""`language_action.convention: reference` against the reference's own texts and chunks for generated tracks
(tests/fixtures/reference/language_actions.{json,npz}: every dataset of the table, both frames; written by
scripts/make_reference_text_fixtures.py with the reference's TF window aggregation and numpy frame code)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lap.config import LanguageActionConfig
from lap.data.shards.samples import episode_chunks, episode_motions
from lap.data.table import TABLE
from lap.language_action import motion_to_text
from lap.types import Episode

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "reference" / "language_actions.json"
DOC = json.loads(FIXTURE.read_text())
with np.load(FIXTURE.with_suffix(".npz")) as _f:
    ARRAYS = {k: _f[k].astype(np.float64) for k in _f.files}


def _episode(name: str) -> Episode:
    get = lambda k: ARRAYS[f"{name}/{k}"]  # noqa: E731
    rot = np.linalg.svd(get("ee_rot"))  # stored in float32: back onto SO(3) as standardization does
    return Episode(
        dataset=name, episode_id="0", embodiment="e", fps=DOC["datasets"][name]["fps"], instruction="x",
        ee_pos=get("ee_pos"), ee_rot=rot[0] @ rot[2], gripper=get("gripper"),
        delta_actions=get("delta_actions") if name == "libero" else None,
    )  # fmt: skip


def test_the_fixture_covers_every_dataset_of_the_table() -> None:
    assert set(DOC["datasets"]) == set(TABLE)


@pytest.mark.parametrize("name", sorted(DOC["datasets"]))
@pytest.mark.parametrize("frame", ["base", "end_effector"])
def test_reference_texts_equal_the_references(name: str, frame: str) -> None:
    entry, ep = DOC["datasets"][name], _episode(name)
    motion = episode_motions(ep, entry["window_steps"], frame, "reference")
    texts = motion_to_text(motion, LanguageActionConfig(convention="reference"))
    assert texts == entry["texts"][frame]


@pytest.mark.parametrize("name", sorted(DOC["datasets"]))
def test_reference_chunks_equal_the_references(name: str) -> None:
    ep = _episode(name)
    want = ARRAYS[f"{name}/chunks"]
    np.testing.assert_allclose(episode_chunks(ep, want.shape[1], "reference"), want, atol=2e-5)


def test_exact_differs_from_the_reference_where_there_is_rotation() -> None:
    """The two conventions are different rules (the fixture's tracks rotate), so the switch matters."""
    differing = 0
    for name, entry in DOC["datasets"].items():
        ep = _episode(name)
        exact = motion_to_text(episode_motions(ep, entry["window_steps"], "end_effector"), LanguageActionConfig())
        differing += sum(a != b for a, b in zip(exact, entry["texts"]["end_effector"], strict=True))
    assert differing > 0.3 * DOC["T"] * len(DOC["datasets"])
