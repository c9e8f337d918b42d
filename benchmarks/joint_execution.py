"""Joint-space execution in the simulator against OSC execution, from one checkpoint, on paired trials.

Each arm (default Panda, a training arm, and UR5e, held out) runs the same N seeded trials (the evaluate stage's
test seeds, evaluate.closed_loop.trials.seed + i, and its settings: actions per query, flow steps, safety) twice:
execution "osc" (robosuite's OSC_POSE on the chunk's end-effector targets, the default pipeline) and "joint"
(robosuite's JOINT_POSITION controller on joint targets that lap.serve.ik.Arm solves from those targets on the
arm's own model: docs/sim.md "Joint execution"). Trial i of both modes has the same seed, hence the same start
and the same flow noise, so the trials pair up.

Reports per arm: success per mode; the paired difference joint - osc with Tango's one-sided score test of
non-inferiority at the margin (H0: p_joint - p_osc <= -margin; lap.eval.paired.PairedTrials.noninferiority) and
its lower confidence bound; and the end-effector tracking of the joint mode (commanded target of each executed
step against the grip site's pose after it, base frame): RMS and max, mm, over all executed steps, over the
successful trials' steps, and over the steps whose target the IK reached (lap.sim.closed_loop.REACHED_MM: a
target past a joint limit is not) and of those over the steps without contact between the robot and anything
else (a target pressed into the table or the cube is blocked by it, and no controller tracks it); and over every
step, the joint path: the achieved pose against the forward kinematics of the joint target sent (what the joint
controller was asked for, whether or not the IK reached the policy's target).

Both modes run under the same safety box (--workspace): "table" (the default), lap.sim.env.SimEnv.table_workspace,
the grip site at least --table-clearance (15 mm, less than the cube's 20 mm half size, so a grasp at the cube's
centre stays allowed) above the table top and x, y within --table-margin (8 cm) of the cube's placement range and
the start pose, as a deployment's box keeps a gripper off its table; "params" (params.yaml's wide box, +-1 m, which
lets the policy press targets into the table: the first run of this benchmark). Writes everything, with every
trial, as JSON to --out.

    python benchmarks/joint_execution.py [--checkpoint DIR] [--trials 60] [--arms panda ur5e] \\
        [--workspace table] [--seed N] [--executor ray] [--num-cpus N] [--out outputs/benchmarks/joint_execution.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import logging
import time
from pathlib import Path
from typing import Any

from lap.config import ClosedLoopEvalConfig, load_section

log = logging.getLogger("benchmarks.joint_execution")

DEFAULT_CHECKPOINT = "outputs/ray_results/pretrain-lap-tiny-*/checkpoint_001500"
MODES = ("osc", "joint")


def eval_config(params: Path, trials: int, seed: int | None = None) -> ClosedLoopEvalConfig:
    """evaluate.closed_loop of params.yaml (defaults when absent), no videos; execution set per mode later; `seed`
    replaces the first trial seed (a tuning seed for a lever's check; the default is the test seeds)."""
    cfg = load_section("evaluate", params).closed_loop if params.is_file() else ClosedLoopEvalConfig()
    update: dict[str, Any] = {"num_videos": 0, "num_trials": trials}
    if seed is not None:
        update["seed"] = seed
    return cfg.model_copy(update={"trials": cfg.trials.model_copy(update=update)})


def table_box(arm: str, clearance_m: float, margin_m: float, ceiling_m: float) -> tuple[list[float], list[float]]:
    """The arm's safety box around the lift task's table region (lap.sim.env.SimEnv.table_workspace)."""
    from lap.sim.embodiments import EMBODIMENTS
    from lap.sim.env import SimEnv
    from lap.sim.tasks import TASKS

    env = SimEnv(EMBODIMENTS[arm], TASKS["lift"], render=False)
    try:
        return env.table_workspace(clearance_m, margin_m, ceiling_m)
    finally:
        env.close()


def run(args: argparse.Namespace) -> dict[str, Any]:
    from lap.eval.closed_loop import PolicySource, plan_blocks, run_blocks
    from lap.eval.paired import paired_outcomes
    from lap.sim.closed_loop import tracking_summary
    from lap.sim.embodiments import HELD_OUT_ARMS

    matches = sorted(glob.glob(args.checkpoint))
    if not matches:
        raise SystemExit(f"no checkpoint matches {args.checkpoint}")
    checkpoint = matches[-1]
    base = eval_config(args.params, args.trials, args.seed)
    source = PolicySource(checkpoint=checkpoint)
    blocks, boxes = [], {}
    for arm in args.arms:
        safety = base.safety
        if args.workspace == "table":
            low, high = table_box(arm, args.table_clearance, args.table_margin, base.safety.workspace_max[2])
            safety = safety.model_copy(update={"workspace_min": low, "workspace_max": high})
        boxes[arm] = {"workspace_min": safety.workspace_min, "workspace_max": safety.workspace_max}
        for mode in MODES:
            trials = base.trials.model_copy(update={"execution": mode})
            cfg = base.model_copy(update={"trials": trials, "safety": safety})
            blocks += [
                (mode, b)
                for b in plan_blocks(
                    f"lap-{mode}", source, cfg, embodiments=[(arm, arm not in HELD_OUT_ARMS)], num_trials=args.trials
                )
            ]
    start = time.perf_counter()
    outcomes = run_blocks([b for _, b in blocks], executor=args.executor, num_cpus=args.num_cpus, progress=True)
    wall = time.perf_counter() - start
    by: dict[tuple[str, str], list[Any]] = {}
    for (mode, block), outs in zip(blocks, outcomes, strict=True):
        by.setdefault((block.embodiment, mode), []).extend(outs)
    arms = {}
    for arm in args.arms:
        osc = {o.seed: o for o in by[(arm, "osc")]}
        joint = {o.seed: o for o in by[(arm, "joint")]}
        assert set(osc) == set(joint), "the two modes ran different seeds"
        seeds = sorted(osc)
        paired = paired_outcomes([joint[s].success for s in seeds], [osc[s].success for s in seeds])
        arms[arm] = {
            "seen": arm not in HELD_OUT_ARMS,
            "trials": len(seeds),
            "success": {
                "osc": paired.champion_successes / len(seeds),
                "joint": paired.challenger_successes / len(seeds),
            },
            "paired": dataclasses.asdict(paired),
            "noninferiority": paired.noninferiority(args.margin, args.alpha),
            "tracking": {  # joint execution (OSC's trials record none)
                "all": tracking_summary([joint[s] for s in seeds]),
                "successes": tracking_summary([joint[s] for s in seeds if joint[s].success]),
            },
            "outcomes": {m: [dataclasses.asdict(d[s]) for s in seeds] for m, d in (("osc", osc), ("joint", joint))},
        }
    return {
        "checkpoint": checkpoint,
        "first_seed": base.trials.seed,
        "trials_per_arm": args.trials,
        "actions_per_query": base.trials.actions_per_query,
        "margin": args.margin,
        "alpha": args.alpha,
        "workspace": args.workspace,
        "boxes": boxes,
        "wall_seconds": round(wall, 1),
        "arms": arms,
    }


def report(result: dict[str, Any]) -> str:
    lines = [
        f"checkpoint {result['checkpoint']}, seeds {result['first_seed']}+, {result['trials_per_arm']} paired trials "
        f"per arm, {result['wall_seconds']:.0f} s",
        f"non-inferiority of joint vs osc: Tango score test (paired), H0 p_joint - p_osc <= -{result['margin']}, "
        f"one-sided alpha {result['alpha']}",
        f"{'arm':<8} {'osc':>6} {'joint':>6} {'b':>3} {'c':>3} {'diff':>6} {'LB':>7} {'p':>7} {'NI':>4}",
    ]
    for arm, r in result["arms"].items():
        ni = r["noninferiority"]
        lines.append(
            f"{arm:<8} {r['success']['osc']:>6.1%} {r['success']['joint']:>6.1%} {r['paired']['challenger_only']:>3} "
            f"{r['paired']['champion_only']:>3} {ni['difference']:>+6.2f} {ni['lower_bound']:>+7.3f} "
            f"{ni['p_value']:>7.4f} {'yes' if ni['noninferior'] else 'no':>4}"
        )
    for arm, box in result.get("boxes", {}).items():
        lines.append(
            f"{arm} safety box ({result.get('workspace')}), base frame, m: "
            f"{box['workspace_min']} .. {box['workspace_max']}"
        )
    lines.append("b: joint-only successes, c: osc-only; LB: one-sided (1 - alpha) Tango lower bound on the difference")
    lines.append("joint execution tracking, base frame, mm (reached: steps whose target the IK reached within 1 mm;")
    lines.append("free: reached, the robot touching nothing outside itself before and after the step;")
    lines.append("joint path: every step, the achieved pose against the forward kinematics of the joint target sent)")
    lines.append(f"{'arm':<8} {'trials':<10} {'steps':>6} {'rms':>7} {'max':>7} {'reached':>8} {'rms':>7} {'max':>7} "
                 f"{'free':>6} {'rms':>7} {'max':>7} {'path rms':>9} {'max':>7}")  # fmt: skip
    for arm, r in result["arms"].items():
        for which, t in r["tracking"].items():
            if t is not None:
                lines.append(
                    f"{arm:<8} {which:<10} {t['steps']:>6} {t['position_rms_mm']:>7.2f} {t['position_max_mm']:>7.2f} "
                    f"{t['reached_steps']:>8} {t['reached_position_rms_mm']:>7.2f} "
                    f"{t['reached_position_max_mm']:>7.2f} "
                    f"{t['free_steps']:>6} {t['free_position_rms_mm']:>7.2f} {t['free_position_max_mm']:>7.2f} "
                    f"{t['joint_path_rms_mm']:>9.2f} {t['joint_path_max_mm']:>7.2f}"
                )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", default=DEFAULT_CHECKPOINT, help="checkpoint directory (a glob: the last)")
    parser.add_argument("--trials", type=int, default=60, help="paired trials per arm")
    parser.add_argument("--arms", nargs="+", default=["panda", "ur5e"])
    parser.add_argument("--seed", type=int, default=None, help="first trial seed (default: the test seeds)")
    parser.add_argument("--margin", type=float, default=0.10)
    parser.add_argument("--alpha", type=float, default=0.05)
    parser.add_argument(
        "--workspace", choices=["table", "params"], default="table",
        help="safety box of both modes: table (SimEnv.table_workspace) or params.yaml's wide box",
    )  # fmt: skip
    parser.add_argument("--table-clearance", type=float, default=0.015, help="grip site above the table top, m")
    parser.add_argument("--table-margin", type=float, default=0.08, help="x, y beyond the cube's placement, m")
    parser.add_argument("--executor", choices=["ray", "local"], default="ray")
    parser.add_argument("--num-cpus", type=int, default=None, help="local Ray's CPUs (default every core)")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"), help="evaluate.closed_loop settings")
    parser.add_argument("--out", type=Path, default=Path("outputs/benchmarks/joint_execution.json"))
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    result = run(args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(report(result))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
