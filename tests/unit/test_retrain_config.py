"""The `retrain:` section: the repository's params.yaml validates, and bad gate settings name the key and the fix."""

from __future__ import annotations

import pytest

from lap.config import ConfigError, load_params, validate_params
from lap.retrain.runner import EXIT_FAILED, EXIT_OK, EXIT_REJECTED, RetrainPaths, exit_code


def test_repository_params_have_a_valid_retrain_section(repo_root) -> None:
    cfg = load_params(repo_root / "params.yaml").retrain
    assert cfg.targets == ("pretrain@lap",) and cfg.refresh_stage == "fetch"
    assert set(cfg.gate.offline.metrics) == {"seen/action_mse", "unseen/action_mse"}
    paths = RetrainPaths.of(cfg, repo_root)
    assert paths.lock == repo_root / "outputs" / "retrain" / "retrain.lock"
    assert paths.history("x") == repo_root / "outputs" / "retrain" / "decisions" / "x.json"


@pytest.mark.parametrize(
    ("retrain", "message"),
    [
        ({"gate": {"offline": {"metrics": ["seen/token_accuracy"]}}}, "gate.offline.metrics: .*lower is better"),
        ({"gate": {"offline": {"metrics": ["val/action_mse"]}}}, r"expected <seen\|unseen>/<metric>"),
        (
            {"gate": {"offline": {"max_value": {"unseen/flow_loss": 1.0}}}},
            "retrain.gate.offline.max_value: names metrics not in metrics",
        ),
        ({"gate": {"closed_loop": {"min_improvement": 1.5}}}, "min_improvement: must be <= 1"),
        (
            {
                "gate": {"closed_loop": {"population": "unseen"}},
                "evaluation": {"closed_loop": {"unseen_embodiments": []}},
            },
            "retrain.gate.closed_loop.population: 'unseen' but no unseen embodiment is run",
        ),
        (
            {"gate": {"offline": {"metrics": []}}, "evaluation": {"closed_loop": {"enabled": False}}},
            "retrain.gate: the gate has no criterion",
        ),
        ({"targetz": ["pretrain@lap"]}, "retrain.targetz: unknown key"),
    ],
)
def test_bad_settings_are_named(retrain: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        validate_params({"retrain": retrain})


def test_exit_codes() -> None:
    cfg = validate_params({}).retrain
    strict = validate_params({"retrain": {"fail_on_rejection": True}}).retrain
    assert [exit_code({"status": s}, cfg) for s in ("no_new_data", "promoted", "rejected", "failed")] == [
        EXIT_OK, EXIT_OK, EXIT_OK, EXIT_FAILED,
    ]  # fmt: skip
    assert exit_code({"status": "rejected"}, strict) == EXIT_REJECTED == 3
