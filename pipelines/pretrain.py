"""DVC stages `pretrain` (a matrix over methods) and `pretrain_scaling` (over model presets).

    python -m pipelines.pretrain [--params params.yaml] [--method lap] [--preset tiny] [--set KEY=VALUE ...]
                                 [--executor ray|local] [--run-key KEY] [--out FILE] [--scaling] [--base-dir DIR]

The single entry point of pre-training: `dvc repro`, `ray job submit --address ... --working-dir . --
python -m pipelines.pretrain ...` and `lap train pretrain` all run this. It reads the `pretrain`,
`model`, `loader`, `language_action` and `tracking` sections and the shards stage's output, creates
the MLflow run, trains (Ray Train, or this process with --executor local), logs the final
checkpoint to MLflow and writes <pretrain.out_dir>/<method>-<preset>.json: run key, MLflow run id,
checkpoint path, final metrics. Rerunning an identical configuration resumes the same run.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Any

from lap.config import Params, apply_overrides
from lap.train import driver
from pipelines._stage import entry_point, stage_params, stage_parser

logger = logging.getLogger("pipelines.pretrain")


def run(params: Params, *, method: str | None = None, preset: str | None = None, run_key: str | None = None,
        out: Path | None = None, scaling: bool = False, base: Path | None = None) -> dict[str, Any]:  # fmt: skip
    """Pre-train `method` (default: model.variant) at `preset` (default: model.preset) and write its manifest to
    `out` (default: <pretrain.out_dir>/<method>-<preset>.json); `scaling` trains pretrain.scaling_num_steps
    steps (the model-size study). Returns the manifest."""
    base = (base or Path.cwd()).resolve()
    if scaling and params.pretrain.scaling_num_steps:
        params = apply_overrides(params, [f"pretrain.num_steps={params.pretrain.scaling_num_steps}"])
    method = method or params.model.variant
    job = driver.pretrain_job(params, method, preset, base_dir=base, run_key=run_key)
    return driver.run(job, out or base / params.pretrain.out_dir / f"{method}-{job.model.preset}.json")


@entry_point(logger)
def main(argv: list[str] | None = None) -> None:
    parser = stage_parser("pretrain", __doc__)
    parser.add_argument("--method", help="lap, pi05_fast, pi0, vla0 or lap_cotrain (default: model.variant)")
    parser.add_argument("--preset", default=None, help="model preset (default: model.preset)")
    parser.add_argument("--run-key", default=None, help="logical run name (default: a config fingerprint)")
    parser.add_argument("--out", type=Path, default=None, help="manifest (default: <out_dir>/<method>-<preset>.json)")
    parser.add_argument("--scaling", action="store_true", help="model-size study: scaling_num_steps steps")
    args = parser.parse_args(argv)
    params, base = stage_params(args)
    run(params, method=args.method, preset=args.preset, run_key=args.run_key, out=args.out, scaling=args.scaling,
        base=base)  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
