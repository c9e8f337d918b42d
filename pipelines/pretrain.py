"""DVC stages `pretrain` (a matrix over methods), `pretrain_seeds` (over pretrain_seeds.runs: more training seeds
of a method) and `pretrain_scaling` (over model presets).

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

from lap.config import Params, apply_overrides, parse_seed_run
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
    name = method or params.model.variant
    params, method, extra = seed_run(params, name)
    job = driver.pretrain_job(params, method, preset, base_dir=base, run_key=run_key)
    return driver.run(job, out or base / params.pretrain.out_dir / f"{name}-{job.model.preset}.json", extra=extra)


def seed_run(params: Params, name: str) -> tuple[Params, str, dict[str, Any] | None]:
    """(params, method, manifest fields) of a training run's name: a method trains as configured; a run of
    pretrain_seeds.runs, <method>-seed<N>, with pretrain.seed + N and loader.seed + N (other initial weights,
    flow noise, data order and augmentation), its manifest naming the run and its training seed."""
    method, offset = parse_seed_run(name)
    if not offset:
        return params, method, None
    seeds = [f"pretrain.seed={params.pretrain.seed + offset}", f"loader.seed={params.loader.seed + offset}"]
    return apply_overrides(params, seeds), method, {"run": name, "training_seed": offset}


@entry_point(logger)
def main(argv: list[str] | None = None) -> None:
    parser = stage_parser("pretrain", __doc__)
    parser.add_argument("--method", help="lap, pi05_fast, pi0, vla0 or lap_cotrain, or a run of pretrain_seeds.runs "
                        "(<method>-seed<N>: training seed N) (default: model.variant)")  # fmt: skip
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
