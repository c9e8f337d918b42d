"""What every stage entry point shares: one command line, one way to read params, one error rule.

Every `pipelines/<stage>.py` has the same shape: `run(params, ...)` does the stage and returns its manifest
(dvc.yaml, `ray job submit -- python -m pipelines.<stage>` and the `lap` verbs all end there), and `main(argv)`
only parses the command line with `stage_parser`, reads the params with `stage_params` and calls `run`.

Bad input is a ConfigError (a params key path and what was expected) or a ValueError naming the file,
record and field: `entry_point` logs it and exits 2; anything else is a bug and keeps its traceback.
argparse's own usage errors exit 2 too.
"""

from __future__ import annotations

import argparse
import functools
import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from lap.config import ConfigError, Params, apply_overrides, load_params
from lap.logs import setup_logging

EXIT_BAD_INPUT = 2

Main = Callable[[list[str] | None], int | None]


def entry_point(logger: logging.Logger) -> Callable[[Main], Callable[[list[str] | None], int]]:
    """Decorate a stage's `main(argv)`: its return value (None: 0), or 2 after logging a bad-input error."""

    def decorate(main: Main) -> Callable[[list[str] | None], int]:
        @functools.wraps(main)
        def wrapped(argv: list[str] | None = None) -> int:
            try:
                return main(argv) or 0
            except (ConfigError, ValueError) as exc:
                logger.error("%s", exc)
                return EXIT_BAD_INPUT

        return wrapped

    return decorate


def stage_main(
    stage: str, doc: str | None, run: Callable[[Params], Any], logger: logging.Logger, **parser_options: Any
) -> Callable[[list[str] | None], int]:
    """The `main` of a stage whose command line is stage_parser's alone: parse, read the params, `run(params)`."""

    @entry_point(logger)
    def main(argv: list[str] | None = None) -> None:
        run(stage_params(stage_parser(stage, doc, **parser_options).parse_args(argv))[0])

    return main


def stage_parser(
    stage: str, doc: str | None, *, executors: Sequence[str] | None = ("ray", "local"), num_cpus: bool = False
) -> argparse.ArgumentParser:
    """The stage's command line: --params, --set (repeatable), --base-dir, and --executor (one of `executors`,
    None: no such option) and --num-cpus (num_cpus) for the stage's own section; the stage adds its own."""
    parser = argparse.ArgumentParser(prog=f"python -m pipelines.{stage}", description=(doc or "").splitlines()[0])
    parser.add_argument("--params", default="params.yaml", help="params file")
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY.PATH=VALUE",
        help="override a params value (YAML), e.g. pretrain.num_steps=50; repeatable",
    )  # fmt: skip
    parser.add_argument(
        "--base-dir", type=Path, default=None,
        help="directory relative paths are resolved against (default: the working directory; under "
        "`ray job submit --working-dir .` pass the repository's absolute path)",
    )  # fmt: skip
    if executors:
        parser.add_argument("--executor", choices=list(executors), default=None, help=f"override {stage}.executor")
    if num_cpus:
        parser.add_argument("--num-cpus", type=int, default=None, help=f"override {stage}.num_cpus")
    parser.set_defaults(section=stage)
    return parser


def stage_params(args: Any, section: str | None = None) -> tuple[Params, Path]:
    """The params file with --set, --executor and --num-cpus applied (the last two to `section`, by default the
    parser's stage), and the base directory. Also sets up logging, once per process."""
    setup_logging()
    section = section or args.section
    params = load_params(args.params)
    flags = {"executor": getattr(args, "executor", None), "num_cpus": getattr(args, "num_cpus", None)}
    overrides = list(args.overrides) + [f"{section}.{k}={v}" for k, v in flags.items() if v is not None]
    if overrides:
        params = apply_overrides(params, overrides)
    return params, (args.base_dir or Path.cwd()).resolve()
