"""DVC stage `vlm_pretrain` (a matrix over vlm_pretrain.runs, none by default): the tiny VLM pre-trained on a
vision-language corpus the simulator renders and labels itself, before any method is taught actions.

    python -m pipelines.vlm_pretrain [--params params.yaml] [--run seed0] [--set KEY=VALUE ...]

Renders the corpus (lap.sim.vl_corpus: train and held-out scenes, 8 question types), trains the VLM of the
`model` section alone with cross-entropy on the answers, and writes <vlm_pretrain.out_dir>/<run>/:
  vlm/             model.safetensors + lap_vlm.json: what pretrain.vlm_weights loads (load_vlm_weights)
  held_out.jsonl   every held-out question with its answer and the model's
and <out_dir>/metrics/<run>.json: held-out exact-match accuracy and the majority-answer yardstick, per question
type and "all" (DVC metrics, outside the cached folder).
The vlm profile runs seed0 and points pretrain.vlm_weights at its vlm/ (docs/training.md, "VLM pre-training").
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")  # the corpus renders headless; mujoco reads it at import

from lap.config import Params, VlmPretrainConfig  # noqa: E402
from lap.files import absolute  # noqa: E402
from lap.model.weights import save_vlm_weights, vlm_weights_digest  # noqa: E402
from lap.sim import vl_corpus  # noqa: E402
from lap.train import vlm_pretrain  # noqa: E402
from lap.train.job import load_text_tokenizer, tokenizer_dir  # noqa: E402
from pipelines._stage import entry_point, stage_params, stage_parser  # noqa: E402

logger = logging.getLogger("pipelines.vlm_pretrain")


def corpus(cfg: VlmPretrainConfig, seed: int, image_size: int) -> dict[str, Any]:
    """Both splits: scenes, their images and their questions."""
    out: dict[str, Any] = {}
    for split, num in (("train", cfg.num_train_scenes), ("held_out", cfg.num_held_out_scenes)):
        scenes = vl_corpus.make_scenes(split, num, seed=seed, max_objects=cfg.max_objects)
        images = vl_corpus.render_scenes(scenes, image_size=image_size, max_objects=cfg.max_objects)
        out[split] = (scenes, images, vl_corpus.make_questions(scenes, seed=seed, split=split))
    return out


def run(params: Params, *, run_name: str = "seed0", base: Path | None = None) -> dict[str, Any]:
    """Train run `run_name` (seed<N>) and write its folder; returns its metrics."""
    base = (base or Path.cwd()).resolve()
    cfg = params.vlm_pretrain
    seed = VlmPretrainConfig.run_seed(run_name)
    out_dir = Path(absolute(cfg.out_dir, base)) / run_name
    import torch

    torch.set_num_threads(cfg.num_threads)
    started = time.perf_counter()
    tokenizer = load_text_tokenizer(tokenizer_dir(Path(absolute(cfg.shards_dir, base))))
    model = vlm_pretrain.build_vlm(params.model, tokenizer, seed=seed)
    data = corpus(cfg, seed, model.config.vision.image_size)
    render_s = time.perf_counter() - started
    _, train_images, train_qs = data["train"]
    _, held_images, held_qs = data["held_out"]
    rows = [vlm_pretrain.Row(q.scene, q.question, q.answer) for q in train_qs]
    trained = vlm_pretrain.train_vlm(model, train_images, rows, tokenizer, cfg, seed=seed)
    held_rows = [vlm_pretrain.Row(q.scene, q.question, q.answer) for q in held_qs]
    answers = vlm_pretrain.answer_questions(model, held_images, held_rows, tokenizer, cfg)
    majority = vl_corpus.majority_answers(train_qs)
    metrics = {
        "held_out/accuracy": vl_corpus.exact_match(held_qs, answers),
        "held_out/majority_accuracy": vl_corpus.exact_match(held_qs, [majority[q.kind] for q in held_qs]),
        "num_train_questions": len(train_qs),
        "num_held_out_questions": len(held_qs),
        **trained,
        "render_seconds": round(render_s, 1),
        "seconds": round(time.perf_counter() - started, 1),
    }
    vlm_dir = save_vlm_weights(model, out_dir / "vlm", {"run": run_name, "seed": seed, "metrics": metrics})
    metrics["vlm_sha256"] = vlm_weights_digest(vlm_dir)
    metrics_file = Path(absolute(cfg.out_dir, base)) / "metrics" / f"{run_name}.json"
    metrics_file.parent.mkdir(parents=True, exist_ok=True)
    metrics_file.write_text(json.dumps(metrics, indent=1))
    with (out_dir / "held_out.jsonl").open("w") as f:
        for q, a in zip(held_qs, answers, strict=True):
            f.write(json.dumps({"scene": q.scene, "kind": q.kind, "question": q.question, "answer": q.answer,
                                "predicted": a}) + "\n")  # fmt: skip
    logger.info("vlm_pretrain %s: held-out accuracy %.3f (majority %.3f) in %.0f s -> %s", run_name,
                metrics["held_out/accuracy"]["all"], metrics["held_out/majority_accuracy"]["all"], metrics["seconds"],
                out_dir)  # fmt: skip
    return metrics


@entry_point(logger)
def main(argv: list[str] | None = None) -> None:
    parser = stage_parser("vlm_pretrain", __doc__, executors=None)
    parser.add_argument("--run", default="seed0", help="seed<N>: corpus and training seed N (default: seed0)")
    args = parser.parse_args(argv)
    params, base = stage_params(args)
    run(params, run_name=args.run, base=base)


if __name__ == "__main__":
    sys.exit(main())
