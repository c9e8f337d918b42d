"""DVC stage `finetune` (a matrix over methods and numbers of demonstrations).

    python -m pipelines.finetune [--params params.yaml] [--method lap] [--preset tiny] [--episodes N]
                                 [--embodiment NAME] [--from CHECKPOINT] [--set KEY=VALUE ...]
                                 [--executor ray|local] [--out FILE] [--base-dir DIR]

Fine-tunes a pre-trained checkpoint (by default the one named in <finetune.pretrained_dir>/
<method>-<preset>.json, the pretrain stage's manifest) on a held-out embodiment with N demonstrations:
the shards stage's eval/<embodiment> split is cut into N training episodes and the remaining
validation episodes (lap/data/shards/finetune.py), and the model keeps the checkpoint's architecture
with lambda = finetune.language_loss_weight (0.4). With `finetune.mixture: NAME` (your own data, a
mixture of data.mixtures) the pool is that mixture instead: this stage builds its stats and shards
under <finetune.data_dir>/<NAME>/ (its own statistics, the checkpoint's tokenizers; docs/your-data.md).
Same tracking and outputs as pipelines.pretrain; the manifest also lists the episodes trained on, so
evaluation can use the others.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import Any

from lap.config import Params
from lap.data.shards.finetune import held_out_embodiments, make_finetune_shards, make_mixture_finetune_shards
from lap.model.config import derive
from lap.train import driver
from lap.train.checkpoint import TOKENIZER, checkpoint_language_action, describe_weights, read_config
from lap.train.job import TrainJob, absolute, make_job
from pipelines._stage import entry_point, stage_params, stage_parser

logger = logging.getLogger("pipelines.finetune")

ROWS_PER_GROUP = 32
"""Row groups of the fine-tuning shards: small, so that every rank gets units from a few demonstrations."""


def pretrained_checkpoint(params: Params, method: str, preset: str, base: Path) -> Path:
    manifest = Path(absolute(params.finetune.pretrained_dir, base)) / f"{method}-{preset}.json"
    if not manifest.is_file():
        raise ValueError(f"{manifest}: missing; run the pretrain stage for {method} {preset} first (or pass --from)")
    return Path(json.loads(manifest.read_text())["checkpoint"])


def finetune_job(
    params: Params, checkpoint: Path, embodiment: str, num_episodes: int, data_dir: Path, base: Path
) -> TrainJob:
    pretrained = read_config(checkpoint)
    lang = checkpoint_language_action(pretrained, params.language_action, what=f"fine-tuning {checkpoint}")
    cfg = params.finetune
    bf16_base = cfg.lora is not None and cfg.lora.base_dtype == "bfloat16"  # its matmuls run in bfloat16 (lora.py)
    model = derive(pretrained.model, language_loss_weight=cfg.language_loss_weight,
                   **({"compute_dtype": "bfloat16"} if bf16_base else {}))  # fmt: skip
    train = cfg.model_copy(update={"shards_dir": str(data_dir), "tokenizer_dir": str(checkpoint / TOKENIZER)})
    tags = {"embodiment": embodiment, "num_episodes": str(num_episodes), "pretrained_run_key": pretrained.run_key}
    if cfg.lora is not None:  # before any training: the targets must be Linear layers of this model
        from lap.model.vla import build_model
        from lap.train.lora import check_targets

        check_targets(build_model(model, device="meta"), cfg.lora)
    return make_job(
        params, train, model, stage="finetune", method=pretrained.method, base_dir=base,
        init_checkpoint=str(checkpoint), tags=tags, language_action=lang, lora=cfg.lora,
        vlm_origin=pretrained.vlm_origin,  # the VLM the pre-trained weights started from
    )  # fmt: skip


def run(params: Params, *, method: str | None = None, preset: str | None = None, episodes: int | None = None,
        embodiment: str | None = None, mixture: str | None = None, checkpoint: Path | None = None,
        out: Path | None = None, base: Path | None = None) -> dict[str, Any]:  # fmt: skip
    """Fine-tune the pre-trained `method` at `preset` (default: model.variant, model.preset; or `checkpoint`) on
    `episodes` demonstrations (default: finetune.num_episodes[0]) of a held-out `embodiment` (default:
    finetune.target_embodiment or the shards' first), or of your own `mixture` (default: finetune.mixture), and
    write the manifest to `out` (default: under finetune.out_dir). Returns the manifest."""
    base = (base or Path.cwd()).resolve()
    cfg = params.finetune
    method, preset = method or params.model.variant, preset or params.model.preset
    checkpoint = checkpoint or pretrained_checkpoint(params, method, preset, base)
    num_episodes = episodes or cfg.num_episodes[0]
    mixture = mixture or cfg.mixture
    # before any data is built: the params file's language_action must be the checkpoint's, which a mixture's
    # shards are then written with
    lang = checkpoint_language_action(read_config(checkpoint), params.language_action, what=f"fine-tuning {checkpoint}")
    params = params.model_copy(update={"language_action": lang})
    if mixture is not None:
        embodiment = embodiment or cfg.target_embodiment
        name = embodiment or mixture
        data_dir = Path(absolute(cfg.data_dir, base)) / f"{mixture}-{name}-{num_episodes}"
        data = make_mixture_finetune_shards(
            params, mixture, embodiment, num_episodes, seed=cfg.episode_seed, checkpoint=checkpoint, base=base,
            build_dir=Path(absolute(cfg.data_dir, base)) / mixture, out_dir=data_dir, rows_per_group=ROWS_PER_GROUP,
        )  # fmt: skip
        embodiment = name
    else:
        source = Path(absolute(cfg.shards_dir, base))
        embodiment = embodiment or cfg.target_embodiment or _first_held_out(source)
        data_dir = Path(absolute(cfg.data_dir, base)) / f"{embodiment}-{num_episodes}"
        data = make_finetune_shards(
            source, embodiment, num_episodes, seed=cfg.episode_seed, out_dir=data_dir, rows_per_group=ROWS_PER_GROUP
        )
    job = finetune_job(params, checkpoint, embodiment, num_episodes, data_dir, base)
    out = out or base / cfg.out_dir / f"{job.method}-{job.model.preset}-{embodiment}-{num_episodes}.json"
    extra = {
        "pretrained_checkpoint": str(checkpoint),
        "init_weights": describe_weights(checkpoint),  # the pre-trained checkpoint's inference (EMA) weights
        "finetune_data": str(data_dir),
        **data["finetune"],
    }
    return driver.run(job, out, extra=extra)


@entry_point(logger)
def main(argv: list[str] | None = None) -> None:
    parser = stage_parser("finetune", __doc__)
    parser.add_argument("--method", help="pre-trained method (default: model.variant)")
    parser.add_argument("--preset", help="its model preset (default: model.preset)")
    parser.add_argument("--episodes", type=int, help="demonstrations (default: finetune.num_episodes[0])")
    parser.add_argument("--embodiment", help="held-out embodiment (default: finetune.target_embodiment or the first)")
    parser.add_argument("--mixture", help="fine-tune on this mixture of data.mixtures (default: finetune.mixture)")
    parser.add_argument("--from", dest="checkpoint", type=Path, help="pre-trained checkpoint directory")
    parser.add_argument("--out", type=Path, help="manifest JSON (default: under finetune.out_dir)")
    args = parser.parse_args(argv)
    params, base = stage_params(args)
    run(params, method=args.method, preset=args.preset, episodes=args.episodes, embodiment=args.embodiment,
        mixture=args.mixture, checkpoint=args.checkpoint, out=args.out, base=base)  # fmt: skip


def _first_held_out(shards_dir: Path) -> str:
    from lap.data.shard_files import load_manifest

    names = held_out_embodiments(load_manifest(shards_dir))
    if not names:
        raise ValueError(f"{shards_dir}: no held-out embodiment (eval/<embodiment> split) to fine-tune on")
    return names[0]


if __name__ == "__main__":
    sys.exit(main())
