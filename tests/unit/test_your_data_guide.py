"""docs/your-data.md's steps 4 and 6 as `make test` checks them (issue 28, item 10): the fine-tuning mixture the
guide shows trains on its source (no `weight: 0`), and the guide's commands, the step-6 target
`finetune@lap-4` among them, are the ones tests/e2e/test_your_data_pipeline.py runs (that test is slow and runs
in `make test-all` only; this one reads the page)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import yaml

GUIDE = Path(__file__).resolve().parents[2] / "docs" / "your-data.md"


def _step(text: str, number: int) -> str:
    match = re.search(rf"^## {number}\. .*?(?=^## )", text, flags=re.MULTILINE | re.DOTALL)
    assert match, f"{GUIDE}: no section '## {number}.'"
    return match.group(0)


def test_the_guides_fine_tuning_mixture_trains_on_its_source():
    step = _step(GUIDE.read_text(), 4)
    blocks = re.findall(r"^```yaml\n(.*?)^```", step, flags=re.MULTILINE | re.DOTALL)
    block = next((b for b in blocks if "mixtures:" in b), None)
    assert block is not None, f"{GUIDE}: step 4 shows no data.mixtures block"
    doc = yaml.safe_load("\n".join(line for line in block.splitlines() if line.strip() != "..."))
    sources = doc["data"]["mixtures"]["arm6_demo"]
    assert sources == [{"name": "arm6_demo", "path": "data/raw/arm6", "entry": "arm6_demo"}], sources
    assert all(float(s.get("weight", 1.0)) > 0 for s in sources)  # weight 0: "no source with weight > 0"


def test_the_guides_commands_are_the_e2e_tests_and_name_the_stage():
    from tests.e2e.test_your_data_pipeline import COMMANDS, guide_commands

    assert guide_commands(GUIDE.read_text()) == [shlex.join(shlex.split(c)) for c in COMMANDS]
    step6 = guide_commands(_step(GUIDE.read_text(), 6))
    assert step6 and shlex.split(step6[0])[:5] == ["dvc", "exp", "run", "-s", "finetune@lap-4"], step6  # the target
