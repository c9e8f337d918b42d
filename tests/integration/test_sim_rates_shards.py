"""sim.recording end to end: arms recorded at their own rates and in their own action conventions go through the
stats and shards stages like the default's, each row carrying its episode's rate."""

from __future__ import annotations

import pyarrow.parquet as pq
import pytest

from lap import config

pytestmark = [pytest.mark.sim, pytest.mark.slow]

RECORDING = {
    "sawyer": {"fps": 20, "action_convention": "ee_delta_ee"},
    "ur5e": {"fps": 25, "action_convention": "ee_absolute_base_grip01"},
}


def test_mixed_rates_and_conventions_build_shards(tmp_path):
    from pipelines import shards, sim, stats

    root = str(tmp_path)
    params = config.validate_params({
        "sim": {
            "out_dir": f"{root}/sim", "training_embodiments": ["panda", "sawyer"], "held_out_embodiments": ["ur5e"],
            "training_episodes": 2, "held_out_episodes": 1, "image_size": 16, "executor": "local", "progress": False,
            "recording": RECORDING,
        },
        "data": {
            "mixture": "sim", "mixtures": {"sim": [{"name": "sim", "path": f"{root}/sim", "entry": "sim"}]},
            "val_fraction": 0.025, "val_episodes": 0,
        },
        "stats": {"out_dir": f"{root}/stats", "executor": "local", "progress": False},
        "shards": {"out_dir": f"{root}/shards", "stats_dir": f"{root}/stats", "executor": "local", "progress": False},
        "evaluate": {"closed_loop": {"image_size": 16, "embodiment_fps": {"sawyer": 20, "ur5e": 25}}},
    })  # fmt: skip
    manifest = sim.run(params)
    assert {b["embodiment"]: b["episodes"] for b in manifest["blocks"]} == {"panda": 2, "sawyer": 2, "ur5e": 1}
    stats.run(params)
    shards.run(params)
    rates = {}
    for path in sorted((tmp_path / "shards").rglob("*.parquet")):
        table = pq.read_table(path, columns=["embodiment", "fps"]).to_pydict()
        for emb, fps in zip(table["embodiment"], table["fps"], strict=True):
            rates.setdefault(emb, set()).add(fps)
    assert rates["panda"] == {10.0} and rates["sawyer"] == {20.0}
    assert rates["ur5e"] == {25.0}  # held out: its eval shards
