"""LoRA against full fine-tuning of the same pre-trained checkpoint, in closed loop on the same trials.

From the embedded default's pre-trained lap checkpoint (the pretrain manifest's), both arms fine-tune with the
default's recipe (params.yaml `finetune:`: N = finetune.num_episodes[0] = 4 demonstrations of
finetune.target_embodiment, UR5e, 60 steps, the same shards, seed and optimizer), one with every weight
training, one with LoRA adapters only (finetune.lora; defaults below, chosen before any trial ran and not
tuned on these seeds). The LoRA checkpoint is merged (`lap lora merge`) and both final checkpoints' EMA
weights run the same closed-loop trials: UR5e lift, test seeds evaluate.closed_loop.trials.seed + 0 .. N - 1
(checked against the demonstrations' seeds), as Ray tasks over the cores as the evaluate stage runs them.

Printed and written to <out>/lora_vs_full.json: success k/n of each arm with its Clopper-Pearson interval,
the ratio LoRA / full, the paired exact two-sided McNemar p (lap.eval.paired), trainable parameters and the
fine-tune's wall time (the finetune stage's manifest `seconds`: Ray start-up and checkpointing included).

    .venv/bin/python benchmarks/lora_vs_full.py [--out DIR] [--trials 20] [--rank 16] [--alpha 16]
        [--targets q_proj,k_proj,...] [--pretrain-manifest FILE] [--shards DIR] [--sim-dir DIR]

Inputs are read only; everything (fine-tuning shards, Ray results, MLflow store, merged checkpoint) goes
under --out.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path
from typing import Any

from lap.config import LoraConfig, Params, load_params
from lap.eval.closed_loop import PolicySource, plan_blocks, run_blocks, summarize
from lap.eval.paired import pair_trials
from lap.logs import setup_logging
from lap.train.checkpoint import read_config
from pipelines import finetune
from pipelines.evaluate import check_trial_seeds

log = logging.getLogger("benchmarks.lora_vs_full")

FRESH = Path(".")
"""Where the embedded default ran (`make run` in this checkout; the figures in docs/results.md were run against a
fresh clone's, `--pretrain-manifest CLONE/outputs/pretrain/lap-tiny.json --shards ... --sim-dir ...`): its
pretrain manifest, shards and recorded demonstrations."""


def parse_args() -> argparse.Namespace:
    defaults = LoraConfig()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("outputs/benchmarks/lora_vs_full"))
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--pretrain-manifest", type=Path, default=FRESH / "outputs/pretrain/lap-tiny.json")
    parser.add_argument("--shards", type=Path, default=FRESH / "outputs/shards")
    parser.add_argument("--sim-dir", type=Path, default=FRESH / "data/sim")
    parser.add_argument("--trials", type=int, default=20, help="closed-loop trials per arm (UR5e lift)")
    parser.add_argument("--rank", type=int, default=defaults.rank)
    parser.add_argument("--alpha", type=float, default=defaults.alpha)
    parser.add_argument("--targets", default=",".join(defaults.target_modules))
    parser.add_argument("--finetune-executor", choices=["local", "ray"], default="local",
                        help="local: one process, finetune.global_batch_size in micro-batches (no Ray start-up in "
                        "the wall time); ray: the stage's Ray workers")  # fmt: skip
    return parser.parse_args()


def fine_tune(params: Params, checkpoint: Path, out: Path, name: str) -> dict[str, Any]:
    """The finetune stage on the default's first (embodiment, N), its files under `out` (the base directory)."""
    return finetune.run(params, checkpoint=checkpoint, out=out / f"{name}.json", base=out)


def trainable_parameters(manifest: dict[str, Any]) -> int:
    """What the optimizer updated: every parameter, or with LoRA the adapters'."""
    from lap.model.vla import build_model

    job = read_config(Path(manifest["checkpoint"]))
    model = build_model(job.model, device="meta")
    if job.lora is None:
        return model.num_parameters()
    from lap.train.lora import apply_lora, num_adapter_parameters

    return num_adapter_parameters(apply_lora(model, job.lora))


def main() -> None:
    args = parse_args()
    setup_logging()
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    params = load_params(args.params)
    pretrained = Path(json.loads(args.pretrain_manifest.read_text())["checkpoint"])
    ft = params.finetune.model_copy(
        update={"shards_dir": str(args.shards.resolve()), "executor": args.finetune_executor}
    )
    full_params = params.model_copy(update={"finetune": ft.model_copy(update={"lora": None})})
    lora = LoraConfig(rank=args.rank, alpha=args.alpha, target_modules=tuple(args.targets.split(",")))
    lora_params = params.model_copy(update={"finetune": ft.model_copy(update={"lora": lora})})

    runs = {"full": fine_tune(full_params, pretrained, out, "full"),
            "lora": fine_tune(lora_params, pretrained, out, "lora")}  # fmt: skip
    from lap.train.lora import merge_checkpoint

    merged = out / "lora-merged"
    if not merged.exists():
        merge_checkpoint(Path(runs["lora"]["checkpoint"]), merged)
    checkpoints = {"full": Path(runs["full"]["checkpoint"]), "lora": merged}

    ev = params.evaluate
    cl = ev.closed_loop
    trials = cl.trials.model_copy(update={"num_trials": args.trials, "num_videos": 0})
    cl = cl.model_copy(update={"trials": trials})
    seeds = check_trial_seeds(ev.model_copy(update={"closed_loop": cl, "finetune_trials": args.trials,
                                                    "sim_dir": str(args.sim_dir.resolve())}))  # fmt: skip
    embodiment = runs["full"]["embodiment"]
    plans = {
        name: plan_blocks(name, PolicySource(checkpoint=str(path), use_ema=ev.use_ema), cl,
                          embodiments=[(embodiment, False)], num_trials=args.trials)
        for name, path in checkpoints.items()
    }  # fmt: skip
    blocks = [b for plan in plans.values() for b in plan]
    started = time.perf_counter()
    outcomes = iter(run_blocks(blocks, executor=cl.executor, num_cpus=cl.num_cpus, progress=ev.progress))
    eval_seconds = time.perf_counter() - started
    results = {name: summarize(plan, [next(outcomes) for _ in plan], confidence=ev.confidence)
               for name, plan in plans.items()}  # fmt: skip

    paired = pair_trials(results["lora"], results["full"], "unseen")
    k = {name: r.unseen.successes for name, r in results.items()}
    doc = {
        "embodiment": embodiment, "task": cl.tasks, "num_episodes": runs["full"]["num_episodes"],
        "train_episodes": runs["full"].get("train_episodes"), "trial_seeds": seeds["trial_seeds"],
        "pretrained_checkpoint": str(pretrained), "lora": lora.model_dump(mode="json"),
        "finetune_recipe": {k: v for k, v in ft.model_dump(mode="json").items()
                            if k in ("num_steps", "global_batch_size", "micro_batch_size", "optim", "ema")},
        "arms": {
            name: {
                "successes": k[name], "trials": results[name].unseen.trials,
                "success_rate": k[name] / results[name].unseen.trials,
                "cp_interval": [results[name].unseen.cp_low, results[name].unseen.cp_high],
                "trainable_parameters": trainable_parameters(runs[name]),
                "finetune_seconds": runs[name]["seconds"], "checkpoint": str(checkpoints[name]),
                "final_metrics": {m: runs[name]["metrics"].get(m) for m in ("train/loss", "val/flow_loss",
                                                                            "val/action_error")},
                "trials_detail": results[name].to_dict()["tasks"],
            }
            for name in ("full", "lora")
        },
        "ratio_lora_over_full": None if k["full"] == 0 else k["lora"] / k["full"],
        "paired": paired.to_dict() | {"two_sided_p_value": paired.two_sided_p_value()},
        "eval_seconds": round(eval_seconds, 1),
    }  # fmt: skip
    (out / "lora_vs_full.json").write_text(json.dumps(doc, indent=1, default=str))
    for name in ("full", "lora"):
        arm = doc["arms"][name]
        print(f"{name:>5}: {arm['successes']}/{arm['trials']} = {arm['success_rate']:.2f} "
              f"(95% CP [{arm['cp_interval'][0]:.2f}, {arm['cp_interval'][1]:.2f}]), "
              f"{arm['trainable_parameters']:,} trainable parameters, "
              f"fine-tune {arm['finetune_seconds']:.0f} s")  # fmt: skip
    ratio = doc["ratio_lora_over_full"]
    print(f"LoRA / full: {'n/a (full solved none)' if ratio is None else f'{ratio:.2f}'}; paired exact McNemar "
          f"(two-sided) p = {doc['paired']['two_sided_p_value']:.3g} (LoRA only {paired.challenger_only}, "
          f"full only {paired.champion_only}); trials {eval_seconds:.0f} s -> {out / 'lora_vs_full.json'}")  # fmt: skip


if __name__ == "__main__":
    main()
