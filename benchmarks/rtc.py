"""Real-time chunking under an injected inference delay: success and jerk at chunk boundaries, per mode.

For each flow checkpoint, N paired trials (the same seeds, from 100000, and the same noise seeds in every
cell) of Panda lift for each delay d (control steps) and mode (lap/sim/async_run.py: sync, naive, ensemble,
rtc), through the serving path in process (lap.eval.closed_loop.chunk_policy: params.yaml's
evaluate.closed_loop settings, 64 px, 10 Hz, 10 flow steps). Jerk is the mean |third difference| of the
commanded positions at chunk switches (m/s^3); "late" counts held steps (the next chunk had not arrived).

    python benchmarks/rtc.py [--trials 60] [--delays 0 2 4 6] [--checkpoints CKPT ...] [--embodiment panda]
"""

from __future__ import annotations

import argparse
import glob
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # before robosuite is imported
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from lap.sim import import_robosuite_quietly  # noqa: E402

import_robosuite_quietly()

import numpy as np  # noqa: E402
import torch  # noqa: E402

from lap.config import load_params  # noqa: E402
from lap.eval.closed_loop import chunk_policy  # noqa: E402
from lap.sim.async_run import MODES, async_rollout  # noqa: E402
from lap.sim.embodiments import EMBODIMENTS  # noqa: E402
from lap.sim.env import SimEnv  # noqa: E402
from lap.sim.tasks import TASKS  # noqa: E402
from lap.train.checkpoint import load_policy  # noqa: E402

DEFAULT_CHECKPOINTS = tuple(
    f"/tmp/fresh4/outputs/ray_results/pretrain-{method}-tiny-*/checkpoint_001500"
    for method in ("lap", "pi05_fast", "pi0")
)


def run_cell(env: SimEnv, policy, *, mode: str, delay: int, seeds: range, apq: int, max_steps: int) -> dict:
    outs = [
        async_rollout(
            env,
            policy,
            seed=s,
            mode=mode,
            delay_steps=delay,
            actions_per_query=apq,
            max_steps=max_steps,
            reset=policy.reset,
        )  # fmt: skip
        for s in seeds
    ]
    jerks = [o.boundary_jerk for o in outs if np.isfinite(o.boundary_jerk)]
    return {
        "success": np.mean([o.success for o in outs]),
        "jerk": float(np.mean(jerks)) if jerks else float("nan"),
        "late": int(sum(o.late_steps for o in outs)),
    }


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
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = load_params().evaluate.closed_loop
    task = TASKS[args.task]
    max_steps = args.max_steps or round(task.time_limit_s * cfg.fps)
    apq = cfg.trials.actions_per_query
    seeds = range(args.first_seed, args.first_seed + args.trials)
    print(f"{args.embodiment}/{args.task}, {args.trials} paired trials from seed {args.first_seed}, "
          f"{apq} actions per query (interval max(that, d)), {max_steps} steps max")  # fmt: skip
    with SimEnv(EMBODIMENTS[args.embodiment], task, image_size=cfg.image_size, fps=cfg.fps, render=True) as env:
        for pattern in args.checkpoints:
            for ckpt in sorted(glob.glob(pattern)) or [pattern]:
                loaded = load_policy(ckpt, use_ema=True, device="cpu")
                policy = chunk_policy(loaded, cfg, None, loaded.model.config.variant)
                print(f"\n{ckpt} ({loaded.model.config.variant})")
                print(f"{'d':>3} " + " ".join(f"{m + ' succ':>13} {m + ' jerk':>13}" for m in args.modes) + "  late")
                for d in args.delays:
                    start, row, late = time.perf_counter(), [], []
                    for mode in args.modes:
                        cell = run_cell(env, policy, mode=mode, delay=d, seeds=seeds, apq=apq, max_steps=max_steps)
                        row.append(f"{cell['success']:>13.2f} {cell['jerk']:>13.2f}")
                        late.append(str(cell["late"]))
                    print(
                        f"{d:>3} " + " ".join(row) + "  " + "/".join(late) + f"  ({time.perf_counter() - start:.0f} s)"
                    )


if __name__ == "__main__":
    main()
