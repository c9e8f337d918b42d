"""Scheduled retraining: retrain on new data, promote the new model only when it beats the champion.

    python -m pipelines.retrain [--params params.yaml] [--set KEY=VALUE ...]    (= lap retrain --params ...)

Run from the DVC project's root (the cron entry, systemd timer, Kubernetes CronJob and GitHub workflow in
infra/schedule/ do). Reads the `retrain` and `tracking` sections; the stages it reruns read their own.
Takes an exclusive lock, refreshes and checks the sources, and when the data changed reruns the
pipeline (`dvc repro <retrain.targets>`), registers the new model as `challenger`, evaluates it and the
`champion` on the same fixed evaluation and promotes it when the gate passes (lap/retrain/).
The decision goes to <retrain.out_dir>/decision.json, the version's tags and an MLflow run.

Exit codes: 0 no new data, promoted, or rejected; 1 a stage, the evaluation or the registry failed;
2 bad params; 3 rejected with retrain.fail_on_rejection; 75 another retrain holds the lock.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Any

from lap.config import ConfigError, Params
from lap.retrain.lock import RetrainLocked
from lap.retrain.runner import EXIT_CONFIG, EXIT_LOCKED, exit_code, run_retrain
from pipelines._stage import stage_params, stage_parser

logger = logging.getLogger("pipelines.retrain")


def run(params: Params, *, base: Path | None = None) -> dict[str, Any]:
    """One retraining run from the DVC project at `base` (default: the working directory); returns its record
    (decision.json). RetrainLocked when another run holds the lock."""
    return run_retrain(params, (base or Path.cwd()).resolve())


def main(argv: list[str] | None = None) -> int:
    """Not `entry_point`: the exit code tells the scheduler what happened (module docstring)."""
    args = stage_parser("retrain", __doc__, executors=None).parse_args(argv)
    try:
        params, base = stage_params(args)
    except ConfigError as exc:
        logger.error("%s", exc)
        return EXIT_CONFIG
    try:
        record = run(params, base=base)
    except RetrainLocked as exc:
        logger.error("%s", exc)
        return EXIT_LOCKED
    return exit_code(record, params.retrain)


if __name__ == "__main__":
    sys.exit(main())
