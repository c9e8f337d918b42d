"""Sweeps: the paper's baseline and model-size grids as an MLflow parent run with one child per trial.

    python -m pipelines.sweep [--params params.yaml] [--grid baseline] [--executor tune|local]
                              [--set KEY=VALUE ...] [--out FILE] [--base-dir DIR]

Runs every point of sweep.grids.<grid> as a pre-training run (lap/train/sweep.py): with Ray Tune (a
function trial per point, each running a TorchTrainer) or one after another in this process
(--executor local). Writes <sweep.out_dir>/<grid>.json (parent run id, each trial's overrides, run
id, checkpoint and metrics, the best trial) and each trial's manifest under <sweep.out_dir>/<grid>/.
The same grids run as DVC experiments: `dvc exp run --queue -S pretrain.optim.lr=1e-4 ...` (docs/training.md).
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Any

from lap.config import Params
from lap.train.sweep import run_sweep
from pipelines._stage import entry_point, stage_params, stage_parser

logger = logging.getLogger("pipelines.sweep")


def run(
    params: Params, *, grid: str | None = None, out: Path | None = None, base: Path | None = None
) -> dict[str, Any]:
    """Run the sweep grid `grid` (default: sweep.grid) and write its summary to `out` (default:
    <sweep.out_dir>/<grid>.json); returns the summary."""
    base = (base or Path.cwd()).resolve()
    grid = grid or params.sweep.grid
    if grid not in params.sweep.grids:
        raise ValueError(f"--grid {grid!r}: not one of sweep.grids {sorted(params.sweep.grids)}")
    summary = run_sweep(params, grid, base=base, out=out or base / params.sweep.out_dir / f"{grid}.json")
    best = summary["best"]
    if best is not None:
        logger.info("sweep %s: best trial %d (%s = %.4g): %s", grid, best["index"], summary["metric"],
                    best["metric"], best["overrides"])  # fmt: skip
    return summary


@entry_point(logger)
def main(argv: list[str] | None = None) -> None:
    parser = stage_parser("sweep", __doc__, executors=("tune", "local"))
    parser.add_argument("--grid", help="which sweep.grids entry (default: sweep.grid)")
    parser.add_argument("--out", type=Path, help="summary JSON (default: <sweep.out_dir>/<grid>.json)")
    args = parser.parse_args(argv)
    params, base = stage_params(args)
    run(params, grid=args.grid, out=args.out, base=base)


if __name__ == "__main__":
    sys.exit(main())
