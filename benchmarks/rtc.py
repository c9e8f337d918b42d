r"""Real-time chunking under an injected inference delay: success and jerk at chunk boundaries, per mode (issue 31).

For each flow checkpoint, N paired trials (the same seeds, from 100000, and the same noise seeds in every cell) of
Panda lift for each delay d (control steps) and mode (lap/sim/async_run.py: sync, naive, ensemble, rtc), through
the serving path in process (lap.eval.closed_loop.chunk_policy: params.yaml's evaluate.closed_loop settings, 64 px,
10 Hz, 10 flow steps). Jerk is the mean |third difference| of the commanded positions at chunk switches (m/s^3);
"late" counts held steps (the next chunk had not arrived). --beta sets rtc's guidance clip
(evaluate.closed_loop.rtc_beta, default 5: the paper's; validated as params.yaml's), recorded as rtc_beta in rtc.json.

Cells are split into blocks of --block-trials trials, run as tasks (lap.tasks.run_tasks, --executor ray or local,
--num-cpus cores): a worker loads each checkpoint once (lap.eval.closed_loop._loaded) and keeps its SimEnv open
across blocks; a trial depends on its seed only (env.reset(seed), noise seeds from (seed, query index)).
Cells that are identical by construction run once: sync pauses physics during inference (async_rollout sets its
delay to 0), so it is run once per checkpoint and shown on every row; naive at d = 0 is sync (same delay 0, same
interval, no rtc field, the same chunk-selection branch), so it reuses sync's trials. ensemble and rtc at d = 0 run.

The question (issue 31): at d = 4, is rtc not below sync by more than 10 points (paired, one-sided at margin 0.10:
Tango's score test at alpha 0.05, lap.eval.paired.PairedTrials.noninferiority, as benchmarks/joint_execution.py),
and does rtc have the lowest boundary jerk of the asynchronous modes? Per d and asynchronous mode the paired
difference against sync on the same seeds is printed (discordant counts +new/-new, the one-sided 95% lower bound,
the verdict); every trial's outcome and the tables go to --out/rtc.json.

Timing (2 shared cores at load 5-8, --executor ray --num-cpus 2, lap checkpoint): --trials 4 --delays 0 4, 24
trials in 12 blocks, 174 s; --trials 30 --delays 4, 120 trials in 24 blocks, 417 s: ~60 s of start-up (Ray,
checkpoint, SimEnv), then ~3-6 s per trial (wall, 2 workers; 3.0 s in the longer run). The full table (3 checkpoints
x 12 distinct cells x 60 = 2160 trials; 16 cells before the reuse) is ~2160 x 3.0-3.5 s = ~2 h on such a machine,
the other checkpoints assumed as fast as lap's (serially, 16 cells: ~5 h). Runs that fit ~15 minutes on 2 cores
(lap at d = 4 only: 4 cells x 30 trials, 7 min measured; x 60 trials, the issue's N, ~13 min estimated):
    python benchmarks/rtc.py --checkpoints 'outputs/ray_results/pretrain-lap-tiny-*/checkpoint_001500' \
        --delays 4 --trials 60 --num-cpus 2
and the full table (~2 h on 2 cores):
    python benchmarks/rtc.py --num-cpus 2
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import glob
import json
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # before robosuite is imported
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from lap.sim import import_robosuite_quietly  # noqa: E402

import_robosuite_quietly()

import numpy as np  # noqa: E402

from lap.config import apply_overrides, load_params  # noqa: E402
from lap.eval.paired import paired_outcomes  # noqa: E402
from lap.sim.async_run import MODES, async_rollout  # noqa: E402

DEFAULT_CHECKPOINTS = tuple(
    f"outputs/ray_results/pretrain-{method}-tiny-*/checkpoint_001500" for method in ("lap", "pi05_fast", "pi0")
)
MARGIN = 0.10
"""Issue 31's non-inferiority margin: rtc may be at most 10 points below sync."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class Block:
    """Consecutive trials of one (checkpoint, mode, delay) cell: the unit a worker runs."""

    cell: tuple[str, str, int]
    """(checkpoint, mode, injected inference delay in control steps)."""
    seeds: range
    """The trials' seeds, consecutive: the same for every cell, so the cells pair up."""
    embodiment: str
    task: str
    max_steps: int
    cfg: object  # lap.config's ClosedLoopEvalConfig (evaluate.closed_loop)


class _Scripted:
    """The scripted expert as an async chunk policy (checkpoint "scripted": the tests' stand-in)."""

    def __init__(self) -> None:
        from lap.sim.policies import ScriptedPolicy

        self.expert = ScriptedPolicy()

    def reset(self, seed: int) -> None:
        self.expert.reset(seed)

    def __call__(self, obs, rtc=None):
        return self.expert(obs)


@functools.lru_cache(maxsize=8)
def _policy(checkpoint: str, cfg_json: str):
    from lap.config import ClosedLoopEvalConfig
    from lap.eval.closed_loop import _loaded, chunk_policy

    if checkpoint == "scripted":
        return _Scripted()
    loaded = _loaded(checkpoint, True)
    loaded.model.eval()
    return chunk_policy(loaded, ClosedLoopEvalConfig.model_validate_json(cfg_json), None, loaded.model.config.variant)


def run_block(block: Block) -> list[dict]:
    """The block's trials in seed order, each a dict of its AsyncOutcome (a trial depends on its seed only;
    boundary_jerk None: no chunk switch)."""
    import torch

    from lap.eval.closed_loop import _ENVS
    from lap.sim.embodiments import EMBODIMENTS
    from lap.sim.tasks import TASKS

    torch.set_num_threads(1)  # one trial stream per core
    cfg = block.cfg
    checkpoint, mode, delay = block.cell
    policy = _policy(checkpoint, cfg.model_dump_json())
    env = _ENVS.get(EMBODIMENTS[block.embodiment], TASKS[block.task], image_size=cfg.image_size, fps=cfg.fps,
                    render=True)  # fmt: skip
    outs = []
    for seed in block.seeds:
        o = async_rollout(env, policy, seed=seed, mode=mode, delay_steps=delay,
                          actions_per_query=cfg.trials.actions_per_query, max_steps=block.max_steps,
                          reset=policy.reset)  # fmt: skip
        row = dataclasses.asdict(o)
        row["boundary_jerk"] = row["boundary_jerk"] if np.isfinite(row["boundary_jerk"]) else None  # JSON: no NaN
        outs.append(row)
    return outs


def plan(checkpoints: list[str], modes: list[str], delays: list[int], *, first_seed: int, trials: int,
         block_trials: int, **common) -> list[Block]:  # fmt: skip
    """Blocks of every cell to run: sync once per checkpoint (delay 0), naive at d = 0 not at all (it is sync)."""
    cells = []
    for ckpt in checkpoints:
        if "sync" in modes or "naive" in modes and 0 in delays:
            cells.append((ckpt, "sync", 0))
        cells += [(ckpt, m, d) for d in delays for m in modes if m != "sync" and not (m == "naive" and d == 0)]
    return [
        Block(cell=cell, seeds=range(first_seed + i, first_seed + min(i + block_trials, trials)), **common)
        for cell in cells
        for i in range(0, trials, block_trials)
    ]


def run(blocks: list[Block], *, executor: str, num_cpus: int | None) -> dict[tuple[str, str, int], list[dict]]:
    """Every cell's trials in seed order, keyed (checkpoint, mode, delay), whatever the blocks' order."""
    from lap.eval.closed_loop import _ENVS
    from lap.tasks import run_tasks

    try:
        results = run_tasks(run_block, blocks, executor=executor, num_cpus=num_cpus, desc="rtc trials")
    finally:
        if executor == "local":
            _ENVS.close()
    cells: dict[tuple[str, str, int], list[dict]] = {}
    for block, outs in zip(blocks, results, strict=True):
        cells.setdefault(block.cell, []).extend(outs)
    return {key: sorted(outs, key=lambda o: o["seed"]) for key, outs in cells.items()}


def _cell(outs: list[dict]) -> dict:
    jerks = [o["boundary_jerk"] for o in outs if o["boundary_jerk"] is not None]
    successes, late = int(sum(o["success"] for o in outs)), int(sum(o["late_steps"] for o in outs))
    return {"successes": successes, "trials": len(outs), "jerk": float(np.mean(jerks)) if jerks else None, "late": late}


def tables(cells: dict, checkpoints: list[str], modes: list[str], delays: list[int]) -> list[dict]:
    """Per checkpoint and d: each mode's cell summary and each async mode's paired difference against sync."""
    rows = []
    for ckpt in checkpoints:
        sync = cells.get((ckpt, "sync", 0))
        for d in delays:
            row = {"checkpoint": ckpt, "delay": d, "cells": {}, "vs_sync": {}}
            for m in modes:
                key = (ckpt, "sync", 0) if m == "sync" or (m == "naive" and d == 0) else (ckpt, m, d)
                row["cells"][m] = _cell(cells[key])
                if m != "sync" and sync is not None:
                    paired = paired_outcomes([o["success"] for o in cells[key]], [o["success"] for o in sync])
                    row["vs_sync"][m] = dataclasses.asdict(paired) | paired.noninferiority(MARGIN)
            async_jerks = {m: c["jerk"] for m, c in row["cells"].items() if m != "sync" and c["jerk"] is not None}
            row["lowest_jerk_async"] = min(async_jerks, key=async_jerks.get) if async_jerks else None
            rows.append(row)
    return rows


def print_tables(rows: list[dict], modes: list[str]) -> None:
    for ckpt in dict.fromkeys(r["checkpoint"] for r in rows):
        print(f"\n{ckpt}  (sync: physics paused during inference, independent of d: one run shown on every row"
              f"{'; naive at d = 0 is sync' if 'naive' in modes else ''})")  # fmt: skip
        print(f"{'d':>3} " + " ".join(f"{m + ' k/N':>14} {m + ' jerk':>13}" for m in modes) + "  late")
        for r in (r for r in rows if r["checkpoint"] == ckpt):
            cells = [r["cells"][m] for m in modes]
            line = " ".join(f"{c['successes']:>9}/{c['trials']:<4} {c['jerk'] or float('nan'):>13.1f}" for c in cells)
            print(f"{r['delay']:>3} {line}  " + "/".join(str(c["late"]) for c in cells))
        print(
            f"paired vs sync (same seeds): +new/-new discordant, diff [one-sided 95% Tango bound, p], "
            f"non-inferior at -{MARGIN:.2f}"
        )
        for r in (r for r in rows if r["checkpoint"] == ckpt):
            parts = [f"{m} +{v['challenger_only']}/-{v['champion_only']} {v['difference']:+.2f} "
                     f"[>= {v['lower_bound']:+.2f}, p {v['p_value']:.3f}] {'NI' if v['noninferior'] else 'not NI'}"
                     for m, v in r["vs_sync"].items()]  # fmt: skip
            print(f"{r['delay']:>3}  " + "; ".join(parts) + f"; lowest async jerk: {r['lowest_jerk_async']}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--checkpoints", nargs="+", default=list(DEFAULT_CHECKPOINTS), help="Globs of flow checkpoints."
    )
    parser.add_argument("--trials", type=int, default=60, help="Paired trials per cell (seeds first_seed + i).")
    parser.add_argument("--first-seed", type=int, default=100_000)
    parser.add_argument("--delays", type=int, nargs="+", default=[0, 2, 4, 6], help="Inference delays, control steps.")
    parser.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    parser.add_argument("--embodiment", default="panda")
    parser.add_argument("--task", default="lift")
    parser.add_argument("--max-steps", type=int, default=None, help="Default: the task's time limit x fps.")
    parser.add_argument("--block-trials", type=int, default=5, help="Trials per task.")
    parser.add_argument("--executor", choices=("ray", "local"), default="ray")
    parser.add_argument("--num-cpus", type=int, default=os.cpu_count(), help="Cores of the local Ray instance.")
    parser.add_argument(
        "--beta", type=float, default=None, help="rtc's guidance clip (evaluate.closed_loop.rtc_beta, >= 0)."
    )
    parser.add_argument("--out", default="outputs/benchmarks/rtc", help="Folder of rtc.json.")
    args = parser.parse_args()
    from lap.sim.tasks import TASKS

    params = load_params()
    if args.beta is not None:  # validated as params.yaml's: a negative beta names evaluate.closed_loop.rtc_beta
        params = apply_overrides(params, [f"evaluate.closed_loop.rtc_beta={args.beta!r}"])
    cfg = params.evaluate.closed_loop
    task = TASKS[args.task]
    max_steps = args.max_steps or round(task.time_limit_s * cfg.fps)
    checkpoints = [c for p in args.checkpoints for c in (sorted(glob.glob(p)) or [p])]
    modes = ["sync"] + [m for m in args.modes if m != "sync"]  # the reference of every paired difference
    apq = cfg.trials.actions_per_query
    print(f"{args.embodiment}/{args.task}, {args.trials} paired trials from seed {args.first_seed}, "
          f"{apq} actions per query (interval max(that, d)), {max_steps} steps max, "
          f"rtc beta {cfg.rtc_beta:g}")  # fmt: skip
    blocks = plan(checkpoints, modes, args.delays, first_seed=args.first_seed, trials=args.trials,
                  block_trials=args.block_trials, embodiment=args.embodiment, task=args.task, max_steps=max_steps,
                  cfg=cfg)  # fmt: skip
    start = time.perf_counter()
    cells = run(blocks, executor=args.executor, num_cpus=args.num_cpus)
    wall = time.perf_counter() - start
    trials = sum(len(b.seeds) for b in blocks)
    print(f"{trials} trials in {len(blocks)} blocks, {wall:.0f} s wall ({args.executor}, {args.num_cpus} cpus)")
    rows = tables(cells, checkpoints, modes, args.delays)
    print_tables(rows, modes)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    record = {
        "args": vars(args), "rtc_beta": cfg.rtc_beta, "margin": MARGIN, "wall_s": wall, "num_trials_run": trials,
        "tables": rows,
        "trials": [{"checkpoint": c, "mode": m, "delay": d, "outcomes": o} for (c, m, d), o in cells.items()],
    }  # fmt: skip
    (out / "rtc.json").write_text(json.dumps(record, indent=1, default=float))
    print(f"wrote {out / 'rtc.json'}")


if __name__ == "__main__":
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from benchmarks import rtc  # the tasks' functions by module reference: a Ray worker imports them

    rtc.main()
