"""The `lap` command. Each verb is a thin shell over a library function or a pipeline stage."""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from lap import config as config_mod
from lap.logs import setup_logging
from lap.methods import registry as method_registry

if TYPE_CHECKING:
    from lap.serve.sim import ServedChunkPolicy


def _setup_logging(verbose: bool) -> None:
    setup_logging(logging.DEBUG if verbose else logging.INFO, datefmt="%H:%M:%S")


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("-v", "--verbose", is_flag=True, help="Debug logging.")
def main(verbose: bool) -> None:
    """lap: language-action pre-training for vision-language-action models."""
    _setup_logging(verbose)


# -- config ------------------------------------------------------------------------------------------


@main.group()
def config() -> None:
    """Validate and print params.yaml."""


@config.command("check")
@click.argument("params_file", default="params.yaml", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--set", "overrides", multiple=True, metavar="KEY.PATH=VALUE", help="Override a value (YAML).")
@click.option("--profile", default=None, help="Apply a profile of params.yaml `profiles:` first.")
@click.option("--quiet", is_flag=True, help="Only validate; print nothing on success.")
def config_check(params_file: Path, overrides: tuple[str, ...], profile: str | None, quiet: bool) -> None:
    """Validate PARAMS_FILE (every profile of `profiles:` included) and print the resolved configuration."""
    try:
        params = config_mod.load_params(params_file)
        config_mod.check_profiles(params)
        if profile:
            params = config_mod.apply_profile(params, profile)
        if overrides:
            params = config_mod.apply_overrides(params, list(overrides))
    except config_mod.ConfigError as exc:
        click.echo(str(exc), err=True)
        sys.exit(2)
    if not quiet:
        click.echo(config_mod.dump_params(params), nl=False)
    click.echo(f"{params_file}: OK", err=True)


@config.command("profile")
@click.argument("name", required=False)
@click.option("--params", "params_file", default="params.yaml", type=click.Path(dir_okay=False, path_type=Path))
def config_profile(name: str | None, params_file: Path) -> None:
    """Print profile NAME as `dvc exp run` arguments (-S KEY=VALUE ...); without NAME, list the profiles.

    Run one as a DVC experiment: dvc exp run $(lap config profile full-oxe)"""
    try:
        params = config_mod.load_params(params_file)
        if name is None:
            for key, profile in params.profiles.items():
                click.echo(f"{key}: {profile.description}")
            return
        config_mod.apply_profile(params, name)  # validate before handing it to DVC
        overrides = config_mod.profile_overrides(params, name)
    except config_mod.ConfigError as exc:
        click.echo(str(exc), err=True)
        sys.exit(2)
    click.echo(" ".join(f"-S {item}" for item in overrides))


@config.command("dump")
def config_dump() -> None:
    """Print the models' defaults as a params file, in params.yaml's section order, each key under its
    documentation. params.yaml holds the same values except the declared overrides (lap.config.DEFAULT_OVERRIDES)."""
    click.echo(config_mod.dump_defaults(), nl=False)


# -- operations: MLflow server, local Ray head ---------------------------------------------------------

_PARAMS_OPTION = click.option(
    "--params", "params_file", default="params.yaml", type=click.Path(dir_okay=False, path_type=Path)
)


def _ops_section(params_file: Path, name: str) -> config_mod.Section:
    try:
        return config_mod.load_section(name, params_file)
    except config_mod.ConfigError as exc:
        click.echo(str(exc), err=True)
        sys.exit(2)


@main.command("mlflow")
@_PARAMS_OPTION
@click.option("--host", default=None, help="Bind address (default: tracking.server_host, 127.0.0.1).")
@click.option("--port", type=int, default=None, help="Port (default: tracking.server_port, 5000).")
def mlflow_server_cmd(params_file: Path, host: str | None, port: int | None) -> None:
    """Run the MLflow tracking server and UI on the local SQLite store, in the foreground."""
    from lap.services import mlflow_server

    sys.exit(mlflow_server.serve(_ops_section(params_file, "tracking"), host=host, port=port))


@main.group("ray")
def ray_group() -> None:
    """Start, stop and inspect the local Ray head (for `ray job submit`)."""


@ray_group.command("start")
@_PARAMS_OPTION
@click.option("--num-cpus", type=int, default=None, help="CPUs the head offers (default: ray.num_cpus, all).")
def ray_start_cmd(params_file: Path, num_cpus: int | None) -> None:
    """Start a local head with the dashboard on ray.host (127.0.0.1) and print the client settings."""
    from lap.services import ray_cluster

    cfg = _ops_section(params_file, "ray")
    if num_cpus is not None:
        cfg = cfg.model_validate(cfg.model_dump() | {"num_cpus": num_cpus})
    try:
        head = ray_cluster.start_head(cfg)
    except RuntimeError as exc:
        click.echo(str(exc), err=True)
        sys.exit(1)
    click.echo(f"Ray head up: dashboard {head.dashboard_url}, GCS {head.gcs_address}, log {head.log_path}")
    click.echo(f"Point the Ray CLI at it:\n{head.exports()}")


@ray_group.command("stop")
@_PARAMS_OPTION
@click.option("--all", "stop_all", is_flag=True, help="Run `ray stop`: every Ray process on this machine.")
def ray_stop_cmd(params_file: Path, stop_all: bool) -> None:
    """Stop the head `lap ray start` started (only its own processes)."""
    from lap.services import ray_cluster

    cfg = _ops_section(params_file, "ray")
    if stop_all:
        sys.exit(ray_cluster.stop_all(cfg))
    if not ray_cluster.stop_head(cfg):
        click.echo(f"no lap Ray head recorded under {cfg.temp_dir}", err=True)


@ray_group.command("status")
@_PARAMS_OPTION
def ray_status_cmd(params_file: Path) -> None:
    """Show the recorded head and `ray status` (nodes, resources, usage)."""
    from lap.services import ray_cluster

    cfg = _ops_section(params_file, "ray")
    head = ray_cluster.read_head(cfg)
    if head is None:
        click.echo(f"no lap Ray head recorded under {cfg.temp_dir}")
    else:
        click.echo(f"lap Ray head: pid {head.pid}, dashboard {head.dashboard_url}, GCS {head.gcs_address}")
    code, out = ray_cluster.cluster_status(cfg)
    click.echo(out)
    sys.exit(code)


# -- describe: the language-actions of an episode -------------------------------------------------------


@main.command("describe")
@click.argument("episode_file", required=False, type=click.Path(dir_okay=False, path_type=Path))
@click.option("--example", is_flag=True, help="Describe the built-in example trajectory instead of a file.")
@click.option("--frame", type=click.Choice(["base", "end_effector"]), default="base", show_default=True)
@click.option("--window-steps", type=click.IntRange(min=1), default=None, help="Window length in steps.")
@click.option("--fps", type=click.FloatRange(min=0, min_open=True), default=None, help="Episode rate (steps/s).")
@click.option("--dataset", default=None, help="Table entry whose frame rules apply (and whose fps, if none given).")
@_PARAMS_OPTION
def describe_cmd(
    episode_file: Path | None,
    example: bool,
    frame: str,
    window_steps: int | None,
    fps: float | None,
    dataset: str | None,
    params_file: Path,
) -> None:
    """Print the language-action of every window of EPISODE_FILE (.npy/.npz/.json/.parquet; keys in
    docs/language_actions.md), in the chosen frame: what the model is taught.

    language_action.convention (exact | reference) comes from --params; --dataset picks the table entry whose
    end-effector rules apply (its alignment under exact, the reference's per-dataset flips under reference)."""
    from lap.language_action import describe, window_steps_for

    if example == (episode_file is not None):
        raise click.UsageError("give exactly one of EPISODE_FILE and --example")
    if window_steps is not None and fps is not None:
        raise click.UsageError("give at most one of --window-steps and --fps")
    explicit = click.get_current_context().get_parameter_source("params_file") != click.core.ParameterSource.DEFAULT
    cfg = _ops_section(params_file, "language_action") if explicit or params_file.is_file() else None
    cfg = cfg or config_mod.LanguageActionConfig()
    try:
        entry = None
        if dataset is not None:
            from lap.data.table import get_entry

            entry = get_entry(dataset)
        track = describe.example_track() if example else describe.load_track(episode_file)
        rate = fps or track.fps or (entry.fps if entry is not None else None)
        if window_steps is None and cfg.window_steps is None and rate is None:
            raise ValueError(f"{track.source}: no fps in the file; pass --fps or --window-steps")
        steps = window_steps or window_steps_for(rate or 0.0, cfg)
        alignment = None
        if entry is not None and not isinstance(entry.alignment, str):  # FROM_META entries declare none here
            import numpy as np

            alignment = np.asarray(entry.alignment, dtype=float)
        texts = describe.describe_track(track, frame=frame, num_steps=steps, cfg=cfg, dataset=dataset,
                                        alignment=alignment)  # fmt: skip
    except ValueError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    rate_text = f" at {rate:g} fps" if rate else ""
    rules = f", dataset {dataset}" if dataset else ""
    click.echo(f"# {track.source}: {len(texts)} steps{rate_text}, window {steps} steps, frame {frame}, "
               f"convention {cfg.convention}{rules}")  # fmt: skip
    for t, text in enumerate(texts):
        click.echo(f"{t:4d}  {text}")


# -- model: presets and sizes ----------------------------------------------------------------------------


@main.group("model")
def model_group() -> None:
    """Model presets: parameter counts and architecture."""


@model_group.command("info")
@click.argument("preset")
@click.option(
    "--variant",
    type=click.Choice(method_registry.names()),
    default=None,
    help="Variant to count (default: the preset's, lap).",
)
def model_info_cmd(preset: str, variant: str | None) -> None:
    """Print PRESET's parameter counts (VLM, vision tower, expert, total), built on the meta device.

    PRESET may also be a checkpoint directory (its config.yaml's model, e.g. one `lap convert` wrote)."""
    from lap.model.info import describe_preset

    try:
        if Path(preset).is_dir():
            from lap.train.checkpoint import read_config

            click.echo(describe_preset(read_config(preset).model, variant=variant, source=preset))
            return
        click.echo(describe_preset(preset, variant=variant))
    except ValueError as exc:
        click.echo(str(exc), err=True)
        sys.exit(2)


@main.command("convert")
@click.argument("src", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.argument("dst", type=click.Path(file_okay=False, path_type=Path))
@click.option(
    "--tokenizer",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    default=None,
    help="PaliGemma SentencePiece model (paligemma_tokenizer.model); default: one in SRC.",
)
@click.option("--asset", default=None, help="SRC/assets/<ASSET>/norm_stats.json to use (default: the only one).")
@click.option(
    "--action-horizon",
    type=click.IntRange(min=1),
    default=None,
    help="Actions per chunk (not stored in the weights; default: 10 for the libero asset, else 16).",
)
@click.option("--max-token-len", type=click.IntRange(min=1), default=None, help="Text tokens (default: 180).")
@click.option("--overwrite", is_flag=True, help="Replace a non-empty DST.")
def convert_cmd(
    src: Path, dst: Path, tokenizer: Path | None, asset: str | None, action_horizon: int | None,
    max_token_len: int | None, overwrite: bool,
) -> None:  # fmt: skip
    """Convert a reference (lihzha/lap, openpi) checkpoint SRC (params/ + assets/) into a lap checkpoint DST.

    Every leaf is mapped and checked; the architecture is inferred from the leaves' shapes (LAP-3B gives preset
    lap-3b); the checkpoint carries language_action.convention: reference. docs/checkpoints.md.
    """
    from lap.train.convert import convert

    try:
        record = convert(src, dst, tokenizer=tokenizer, asset=asset, action_horizon=action_horizon,
                         max_token_len=max_token_len, overwrite=overwrite)  # fmt: skip
    except (ValueError, FileNotFoundError) as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    click.echo(f"{dst}: {record['num_parameters']:,} parameters from {record['num_leaves']} leaves, "
               f"preset {record['preset'] or '(inferred)'}, asset {record['asset']}, "
               f"action_horizon {record['action_horizon']}, convention reference")  # fmt: skip


# -- plan: per-GPU memory and FLOPs of a training step under fake tensors ---------------------------------


@main.command("plan")
@click.argument("presets", nargs=-1, required=True)
@click.option("--variant", type=click.Choice(method_registry.names()), default=method_registry.DEFAULT,
              show_default=True)  # fmt: skip
@click.option("--strategy", type=click.Choice(["none", "ddp", "fsdp2"]), default="fsdp2", show_default=True)
@click.option("--world-size", type=click.IntRange(min=1), default=8, show_default=True, help="Ranks (GPUs).")
@click.option("--micro-batch", "micro_batches", type=click.IntRange(min=1), multiple=True, default=(8,),
              show_default=True, help="Samples per rank and forward pass; repeatable.")  # fmt: skip
@click.option(
    "--global-batch",
    type=click.IntRange(min=1),
    default=None,
    help="Samples per optimizer step over all ranks (sets the gradient accumulation; default: none).",
)
@click.option("--dtype", type=click.Choice(["bfloat16", "float32"]), default="bfloat16", show_default=True)
@click.option("--activation-checkpointing", "recompute", type=click.Choice(["off", "on", "both"]), default="off",
              show_default=True)  # fmt: skip
@click.option(
    "--attention",
    type=click.Choice(["fused", "math"]),
    default="fused",
    show_default=True,
    help="fused: CPU flash (what CUDA's fused kernels save); math: the softmax kept for backward.",
)
@click.option("--text-tokens", type=click.IntRange(min=2), default=None, help="Default: the preset's max_token_len.")
@click.option("--answer-tokens", type=click.IntRange(min=0), default=None, help="Default: by variant (lap: 32).")
@click.option(
    "--unsharded-accumulation",
    is_flag=True,
    help="fsdp2: accumulate unsharded gradients over the micro-batches (fsdp_reduce_every_micro_batch off).",
)
@click.option("--gpu-gib", type=float, default=None, help="Device memory for `fits` (default: an 80 GB H100).")
@click.option(
    "--lora-rank",
    type=click.IntRange(min=1),
    default=None,
    help="Plan a LoRA fine-tune of this rank (adapters train, the base is frozen; default: a full one).",
)
@click.option("--lora-targets", default=None, help="Comma-separated nn.Linear names (default: finetune.lora's).")
@click.option("--frozen-dtype", type=click.Choice(["float32", "bfloat16"]), default=None,
              help="With --lora-rank: the frozen base matrices' dtype, finetune.lora.base_dtype (default: its "
              "default, float32; bfloat16 needs --dtype bfloat16).")  # fmt: skip
@click.option(
    "--json",
    "json_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Also write every plan as JSON here.",
)
def plan_cmd(presets: tuple[str, ...], variant: str, strategy: str, world_size: int, micro_batches: tuple[int, ...],
             global_batch: int | None, dtype: str, recompute: str, attention: str, text_tokens: int | None,
             answer_tokens: int | None, unsharded_accumulation: bool, gpu_gib: float | None, lora_rank: int | None,
             lora_targets: str | None, frozen_dtype: str | None, json_path: Path | None) -> None:  # fmt: skip
    """Peak memory per rank of one training step of each PRESET (fake tensors, fake process group) and its FLOPs."""
    import json

    from lap.train import plan

    checkpointing = {"off": (False,), "on": (True,), "both": (False, True)}[recompute]
    results = []
    try:
        lora = _plan_lora(lora_rank, lora_targets, frozen_dtype)
        for preset in presets:
            for micro in micro_batches:
                for ac in checkpointing:
                    spec = plan.StepSpec(
                        preset=preset, variant=variant, strategy=strategy, world_size=world_size, micro_batch=micro,
                        micro_batches=plan.accumulation(global_batch, micro, world_size), dtype=dtype,
                        activation_checkpointing=ac, attention=attention, text_tokens=text_tokens,
                        answer_tokens=answer_tokens, fsdp_reduce_every_micro_batch=not unsharded_accumulation,
                        lora=lora,
                    )  # fmt: skip
                    results.append(plan.plan_step(spec))
    except ValueError as exc:
        click.echo(str(exc), err=True)
        sys.exit(2)
    capacity = gpu_gib * 2**30 if gpu_gib else plan.H100_80GB_BYTES
    click.echo(plan.format_table(results, capacity))
    if json_path is not None:
        json_path.write_text(json.dumps([r.to_dict() for r in results], indent=1))


@main.group("lora")
def lora_group() -> None:
    """LoRA fine-tunes: merge a run's adapters into a plain checkpoint (docs/training.md, "LoRA")."""


@lora_group.command("merge")
@click.argument("checkpoint_dir", metavar="CHECKPOINT", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
def lora_merge_cmd(checkpoint_dir: Path, out: Path) -> None:
    """Write OUT: CHECKPOINT (a finetune.lora run's) with its adapters merged into the base weights, a plain
    checkpoint that `lap serve`, the evaluation and fine-tuning load like any other."""
    from lap.train.lora import merge_checkpoint

    try:
        merge_checkpoint(checkpoint_dir, out)
    except ValueError as exc:
        click.echo(str(exc), err=True)
        sys.exit(2)
    click.echo(f"merged {checkpoint_dir} -> {out}")


def _plan_lora(rank: int | None, targets: str | None, base_dtype: str | None = None) -> Any:
    """`lap plan`'s LoRA section (None without --lora-rank); its rank, targets and base dtype validated as
    params.yaml's finetune.lora."""
    from pydantic import ValidationError

    from lap.config import LoraConfig

    if rank is None:
        if targets is not None or base_dtype is not None:
            raise ValueError("--lora-targets and --frozen-dtype need --lora-rank")
        return None
    fields: dict[str, Any] = {"rank": rank}
    if targets is not None:
        fields["target_modules"] = tuple(t.strip() for t in targets.split(",") if t.strip())
    if base_dtype is not None:
        fields["base_dtype"] = base_dtype
    try:
        return LoraConfig(**fields)
    except ValidationError as exc:
        raise ValueError(f"--lora-rank / --lora-targets / --frozen-dtype: {exc}") from None


# -- data: inspect a dataset directory, fetch the sources ------------------------------------------------


@main.command("inspect")
@click.argument("dataset_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--entry", default=None, help="Standardization entry: built-in or in --params' data.entries.")
@click.option("--split", default="train", show_default=True, help="Split to sample.")
@click.option("--instructions", "num_instructions", default=5, show_default=True, help="Instructions to show.")
@click.option("--actions", "num_actions", default=5, show_default=True, help="Language-actions to show per frame.")
@click.option(
    "--params",
    "params_file",
    default=None,
    type=click.Path(dir_okay=False, path_type=Path),
    help="Take the text format (language_action) and your entries (data.entries) from this params file.",
)
@click.option(
    "--suggest", is_flag=True, help="Propose a standardization entry as YAML, with the evidence of each guess."
)
@click.option(
    "--model",
    "model_file",
    default=None,
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="With --suggest: the arm's URDF or MJCF, for a dataset that stores joint positions only.",
)
@click.option("--name", default=None, help="With --suggest: the entry's name (default: the directory's).")
@click.option("--export", "export_file", default=None, type=click.Path(dir_okay=False, path_type=Path),
              help="Also write the first standardized episode as an .npz track for `lap describe`.")  # fmt: skip
@click.option("--verify", is_flag=True, help="Then read every episode, decoding every video frame and image.")
@click.option("--write", "write_params", is_flag=True,
              help="With --suggest: add the entry and a mixture of its name to --params (params.yaml).")  # fmt: skip
def inspect_cmd(
    dataset_dir: Path,
    entry: str | None,
    split: str,
    num_instructions: int,
    num_actions: int,
    params_file: Path | None,
    verify: bool,
    suggest: bool,
    model_file: Path | None,
    name: str | None,
    export_file: Path | None,
    write_params: bool,
) -> None:
    """Print DATASET_DIR's schema, episodes, fps, instructions and first language-actions (RLDS or LeRobot);
    with --verify, decode every frame and list each episode that does not read (exit 2 if any); with --suggest,
    a proposed standardization entry instead (docs/your-data.md)."""
    from lap.data.readers.inspect import inspect_source

    failed = False
    try:
        if suggest:
            from lap.data.readers.suggest import render, suggest_entry

            proposal = suggest_entry(dataset_dir, name=name, model=model_file)
            click.echo(render(proposal, dataset_dir), nl=False)
            if write_params:
                _write_proposal(proposal, dataset_dir, params_file or Path("params.yaml"))
            return
        if write_params:
            raise click.UsageError("--write needs --suggest")
        params = config_mod.load_params(params_file) if params_file else None
        for line in inspect_source(
            dataset_dir, entry=entry, split=split, num_instructions=num_instructions, num_actions=num_actions,
            cfg=params.language_action if params else None, entries=params.data.entries if params else None,
        ):  # fmt: skip
            click.echo(line)
        if export_file is not None:
            from lap.data.readers.inspect import export_episode
            from lap.data.table import get_entry

            if entry is None:
                raise click.UsageError("--export needs --entry")
            chosen = get_entry(entry, params.data.entries if params else None)
            episode = export_episode(dataset_dir, chosen, export_file, split=split)
            click.echo(f"wrote episode {episode} to {export_file}: lap describe {export_file} --frame end_effector")
    except (ValueError, config_mod.ConfigError) as exc:
        click.echo(str(exc), err=True)
        failed = True
    if verify:
        from lap.data.readers.verify import verify_source

        try:
            report = verify_source(dataset_dir)
        except ValueError as exc:
            click.echo(str(exc), err=True)
            sys.exit(2)
        click.echo("\n".join(report.lines()))
        failed = failed or bool(report.errors)
    if failed:
        sys.exit(2)


def _write_proposal(proposal: Any, dataset_dir: Path, params_file: Path) -> None:
    """`inspect --suggest --write`: the entry and its mixture added to params_file, checked like `lap config check`."""
    import yaml

    from lap.data.readers.suggest import params_with_proposal
    from lap.files import atomic_write_bytes

    if not params_file.is_file():
        raise ValueError(f"{params_file}: no such params file to write the entry into (--params)")
    text = params_with_proposal(params_file.read_text(), proposal, dataset_dir, str(params_file))
    config_mod.validate_params(yaml.safe_load(text), source=str(params_file))
    atomic_write_bytes(params_file, text.encode())
    name = proposal.fields["name"]
    click.echo(f"wrote data.entries.{name} and data.mixtures.{name} to {params_file} (the rest of it unchanged)")


@main.command("fetch")
@click.option("--params", "params_file", default="params.yaml", type=click.Path(dir_okay=False, path_type=Path))
def fetch_cmd(params_file: Path) -> None:
    """Mirror the sources of params.yaml `fetch:` into the data directory (the DVC `fetch` stage's run)."""
    from lap.data.fetch import summarize
    from pipelines import fetch as stage

    params = _data_sections(params_file, "fetch", None)
    click.echo(summarize(_stage_run(stage.run, params), params.fetch.manifest))


# -- stats and shards: normalization statistics, language-action shards ------------------------------------

_EXECUTOR_OPTION = click.option(
    "--executor", type=click.Choice(["ray", "local"]), default=None, help="Override the section's executor."
)


def _data_sections(params_file: Path, stage: str, executor: str | None) -> config_mod.Params:
    try:
        params = config_mod.load_params(params_file)
        return config_mod.apply_overrides(params, [f"{stage}.executor={executor}"]) if executor else params
    except config_mod.ConfigError as exc:
        click.echo(str(exc), err=True)
        sys.exit(2)


def _stage_run(run: Any, params: config_mod.Params, **kwargs: Any) -> Any:
    """A stage's `run(params)` (pipelines/<stage>.py); bad input (a ValueError naming what) exits 2."""
    try:
        return run(params, **kwargs)
    except ValueError as exc:
        click.echo(str(exc), err=True)
        sys.exit(2)


@main.command("stats")
@_PARAMS_OPTION
@_EXECUTOR_OPTION
def stats_cmd(params_file: Path, executor: str | None) -> None:
    """Per-dataset and global normalization statistics (the DVC `stats` stage's run: python -m pipelines.stats)."""
    from lap.data.shards.stats import summary_lines
    from pipelines import stats as stage

    manifest = _stage_run(stage.run, _data_sections(params_file, "stats", executor))
    click.echo("\n".join(summary_lines(manifest)))


@main.group("shards")
def shards_group() -> None:
    """Build and inspect the language-action shards."""


@shards_group.command("build")
@_PARAMS_OPTION
@_EXECUTOR_OPTION
def shards_build_cmd(params_file: Path, executor: str | None) -> None:
    """Build the shards (the DVC `shards` stage's run: python -m pipelines.shards); resumes after an interruption."""
    from lap.data.shards.report import summary
    from pipelines import shards as stage

    manifest = _stage_run(stage.run, _data_sections(params_file, "shards", executor))
    click.echo("\n".join(summary(manifest)))


@shards_group.command("inspect")
@click.argument("shards_dir", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option("--split", default="train", show_default=True, help="Split whose first samples are shown.")
@click.option("-n", "--num-samples", type=click.IntRange(min=1), default=4, show_default=True)
@click.option("--png", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Contact sheet path (default: SHARDS_DIR/contact_sheet.png).")  # fmt: skip
def shards_inspect_cmd(shards_dir: Path, split: str, num_samples: int, png: Path | None) -> None:
    """Print the manifest summary and a few decoded samples of SHARDS_DIR; save their images as a contact sheet."""
    from lap.data.shards.report import inspect_shards

    try:
        click.echo(inspect_shards(shards_dir, split=split, num_samples=num_samples, png=png))
    except ValueError as exc:
        click.echo(str(exc), err=True)
        sys.exit(2)


# -- serve: the websocket policy server (openpi protocol) and its ping ----------------------------------


class _ServeGroup(click.Group):
    """`lap serve CHECKPOINT [OPTIONS]` means `lap serve run CHECKPOINT [OPTIONS]`; `lap serve ping` pings."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        if not args or (args[0] not in self.commands and args[0] not in ("-h", "--help")):
            args = ["run", *args]
        return super().parse_args(ctx, args)


def _serve_section(params_file: Path, overrides: tuple[str, ...]) -> config_mod.ServeConfig:
    """params.yaml's serve section (defaults when the default file is absent) with `--set` overrides."""
    explicit = click.get_current_context().get_parameter_source("params_file") != click.core.ParameterSource.DEFAULT
    try:
        params = config_mod.load_params(params_file) if explicit or params_file.is_file() else config_mod.Params()
        keys = [o if o.startswith("serve.") else f"serve.{o}" for o in overrides]
        return config_mod.apply_overrides(params, keys).serve if keys else params.serve
    except config_mod.ConfigError as exc:
        click.echo(str(exc), err=True)
        sys.exit(2)


def _params_language_action(params_file: Path) -> config_mod.LanguageActionConfig | None:
    """The language_action section of a params file given with --params, checked against the checkpoint's (None
    without one: the checkpoint's settings are served, whatever a params.yaml in this directory says)."""
    explicit = click.get_current_context().get_parameter_source("params_file") != click.core.ParameterSource.DEFAULT
    if not explicit:
        return None
    try:
        return config_mod.load_params(params_file).language_action
    except config_mod.ConfigError as exc:
        click.echo(str(exc), err=True)
        sys.exit(2)


@main.group("serve", cls=_ServeGroup)
def serve_group() -> None:
    """Serve a policy over openpi's websocket protocol (`lap serve CHECKPOINT`), or ping a server."""


@serve_group.command("run")
@click.argument("checkpoint", required=False, type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option(
    "--untrained",
    metavar="PRESET",
    default=None,
    help="Serve random weights of PRESET instead of a checkpoint (benchmarks, client tests).",
)
@_PARAMS_OPTION
@click.option("--host", default=None, help="Bind address (default: serve.host, 127.0.0.1).")
@click.option("--port", type=int, default=None, help="Port (default: serve.port, 8000).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=None, help="Default: serve.device.")
@click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override a serve key (YAML value), e.g. --set safety.mode=reject --set max_batch_size=4.",
)
def serve_run_cmd(
    checkpoint: Path | None,
    untrained: str | None,
    params_file: Path,
    host: str | None,
    port: int | None,
    device: str | None,
    overrides: tuple[str, ...],
) -> None:
    """Load CHECKPOINT (EMA weights, norm stats, tokenizer, config) and serve it until Ctrl-C.

    The bearer token, if any, is read from the environment variable serve.token_env (LAP_SERVE_TOKEN).
    """
    import json

    from lap.serve import loading

    flags = {"host": host, "port": port, "device": device}
    # JSON is YAML: `--host ::` must stay the string "::" (bare, YAML reads it as a mapping).
    cfg = _serve_section(
        params_file, (*overrides, *(f"{k}={json.dumps(v)}" for k, v in flags.items() if v is not None))
    )
    lang = _params_language_action(params_file)
    try:
        loading.serve(checkpoint, cfg, untrained=untrained, params_lang=lang)
    except ValueError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)


def _client_token(cfg: config_mod.ServeConfig) -> str | None:
    """The token a client sends: $serve.token_env, checked so that a stray newline is a one-line error."""
    import os

    from lap.serve.protocol import check_token

    return check_token(os.environ.get(cfg.token_env), name=f"${cfg.token_env}")


def _served_policy(url: str, params_file: Path) -> ServedChunkPolicy:
    """The sim's chunk policy backed by the server at `url` (token from serve.token_env)."""
    from lap.serve.protocol import ServeError
    from lap.serve.sim import ServedChunkPolicy

    cfg = _serve_section(params_file, ())
    try:
        return ServedChunkPolicy.connect(url, token=_client_token(cfg))
    except (ServeError, ConnectionError, ValueError) as exc:
        click.echo(f"policy server {url}: {exc}", err=True)
        sys.exit(2)


@serve_group.command("ping")
@click.argument("url", required=False)
@_PARAMS_OPTION
@click.option("-n", "--num-requests", type=click.IntRange(min=1), default=10, show_default=True)
@click.option("--timeout", "timeout_s", type=float, default=10.0, show_default=True, help="Seconds to wait for it.")
def serve_ping_cmd(url: str | None, params_file: Path, num_requests: int, timeout_s: float) -> None:
    """Check a policy server at URL (default: serve.host:serve.port): /healthz, metadata, example requests."""
    from lap.serve.client import ping
    from lap.serve.protocol import ServeError, ws_url

    cfg = _serve_section(params_file, ())
    url = url or ws_url(cfg.host, cfg.port)
    try:
        report = ping(url, token=_client_token(cfg), num_requests=num_requests, connect_timeout_s=timeout_s)
    except (ServeError, ConnectionError, ValueError) as exc:
        click.echo(f"ping {url} failed: {exc}", err=True)
        sys.exit(1)
    click.echo("\n".join(report.lines()))


# -- sim: robosuite demonstrations and the closed-loop env -----------------------------------------------


def _sim_section(params_file: Path) -> config_mod.SimConfig:
    """params.yaml's sim section (defaults when the default params file is absent)."""
    explicit = click.get_current_context().get_parameter_source("params_file") != click.core.ParameterSource.DEFAULT
    try:
        if explicit or params_file.is_file():
            return config_mod.load_section("sim", params_file)
        return config_mod.SimConfig()
    except config_mod.ConfigError as exc:
        click.echo(str(exc), err=True)
        sys.exit(2)


def _headless() -> None:
    import os

    from lap.sim import import_robosuite_quietly

    os.environ.setdefault("MUJOCO_GL", "egl")  # before robosuite is first imported
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import_robosuite_quietly()


@main.group("sim")
def sim_group() -> None:
    """Simulated embodiments (robosuite): demonstrations, demo videos, closed-loop evaluation."""


@sim_group.command("record")
@_PARAMS_OPTION
@click.option("--set", "overrides", multiple=True, metavar="KEY.PATH=VALUE", help="Override a value (YAML).")
def sim_record_cmd(params_file: Path, overrides: tuple[str, ...]) -> None:
    """Record the demonstration datasets of params.yaml `sim:` (the DVC `sim` stage's run)."""
    from pipelines import sim as stage

    try:
        params = config_mod.apply_overrides(config_mod.load_params(params_file), list(overrides))
    except config_mod.ConfigError as exc:
        click.echo(str(exc), err=True)
        sys.exit(2)
    manifest = _stage_run(stage.run, params)
    click.echo(f"sim: {manifest['episodes']} episodes, {manifest['steps']} steps in {manifest['out_dir']}")


@sim_group.command("demo")
@click.option("--embodiment", default="panda", show_default=True, help="Catalog name (lap/sim/embodiments.py).")
@click.option("--task", default="lift", show_default=True, help="lift, stack or pick_place.")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=Path("demo.mp4"), show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--size", type=click.IntRange(min=16), default=256, show_default=True, help="Pixels per view.")
@_PARAMS_OPTION
def sim_demo_cmd(embodiment: str, task: str, out: Path, seed: int, size: int, params_file: Path) -> None:
    """Render one scripted episode (external | wrist view) to an mp4."""
    _headless()
    from lap.sim.closed_loop import demo_video
    from lap.sim.embodiments import get_embodiment
    from lap.sim.tasks import get_task

    cfg = _sim_section(params_file)
    try:
        path, success = demo_video(
            get_embodiment(embodiment), get_task(task), out, seed=seed, size=size, fps=cfg.fps_of(embodiment)
        )
    except ValueError as exc:
        click.echo(str(exc), err=True)
        sys.exit(2)
    click.echo(f"{path}: {embodiment}/{task} seed {seed}, {'success' if success else 'FAILED'}")


@sim_group.command("eval")
@click.option(
    "--policy", "policy_name", type=click.Choice(["scripted", "blind", "random"]), default="scripted", show_default=True
)
@click.option("--embodiment", "embodiments", multiple=True, help="Repeatable; default: the training and held-out arms.")
@click.option("--task", "tasks", multiple=True, help="Repeatable; default: sim.tasks.")
@click.option("--trials", type=click.IntRange(min=1), default=None, help="Default: sim.closed_loop.num_trials.")
@click.option("--seed", type=int, default=None, help="First trial seed (default: sim.closed_loop.seed).")
@click.option(
    "--videos",
    "video_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Save the first sim.closed_loop.num_videos trials of each pair as mp4 here.",
)
@click.option("--render/--no-render", default=None, help="Render camera images (default: sim.closed_loop.render).")
@click.option(
    "--execution",
    type=click.Choice(["osc", "joint"]),
    default=None,
    help="osc: OSC_POSE on end-effector targets; joint: joint-position control through IK (default: "
    "sim.closed_loop.execution).",
)
@click.option(
    "--server",
    "server_url",
    default=None,
    metavar="URL",
    help="Query the policy server at URL (`lap serve`) instead of --policy (the network path).",
)
@click.option(
    "--json",
    "json_out",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Also write every trial's outcome as JSON.",
)
@_PARAMS_OPTION
def sim_eval_cmd(
    policy_name: str,
    embodiments: tuple[str, ...],
    tasks: tuple[str, ...],
    trials: int | None,
    seed: int | None,
    video_dir: Path | None,
    render: bool | None,
    execution: str | None,
    server_url: str | None,
    json_out: Path | None,
    params_file: Path,
) -> None:
    """Run a built-in policy (or a policy server, --server) through the closed-loop env and print success rates."""
    import json

    _headless()
    from lap.serve.protocol import ServeError
    from lap.sim.closed_loop import evaluate, format_results, format_tracking
    from lap.sim.embodiments import get_embodiment
    from lap.sim.policies import make_policy
    from lap.sim.tasks import get_task

    cfg = _sim_section(params_file)
    changes = {"num_trials": trials, "seed": seed, "render": render, "execution": execution}
    loop = cfg.closed_loop.model_copy(update={k: v for k, v in changes.items() if v is not None})
    results = []
    ik = None
    if loop.execution == "joint":
        from lap.serve.ik import sim_arm as ik
    served = _served_policy(server_url, params_file) if server_url else None
    try:
        for name in embodiments or (*cfg.training_embodiments, *cfg.held_out_embodiments):
            for task_name in tasks or cfg.tasks:
                emb, task = get_embodiment(name), get_task(task_name)
                policy = served or make_policy(policy_name)
                label = "server" if served else policy_name
                kwargs = {"image_size": cfg.image_size, "fps": cfg.fps_of(name), "video_dir": video_dir, "ik": ik}
                results.append(evaluate(policy, emb, task, loop, policy_name=label, **kwargs))
    except (ValueError, ConnectionError, ServeError) as exc:  # ServeError: a request to --server failed
        click.echo(str(exc), err=True)
        sys.exit(2)
    finally:
        if served is not None:
            served.close()
    click.echo(format_results(results))
    if loop.execution == "joint":
        click.echo(format_tracking(results))
    if json_out is not None:
        json_out.write_text(json.dumps([r.to_dict() for r in results], indent=1) + "\n")


# -- eval and report: offline + closed-loop evaluation with intervals, the comparison report --------------


@main.command("eval")
@_PARAMS_OPTION
def eval_cmd(params_file: Path) -> None:
    """Evaluate every method of params `evaluate:` offline and in closed loop, with the analyses, into MLflow
    (the DVC `evaluate` stage's run)."""
    from pipelines import evaluate as stage

    manifest = _stage_run(stage.run, _data_sections(params_file, "evaluate", None))
    click.echo(f"evaluate: MLflow parent run {manifest['parent_run_id']}; {manifest['metrics']}")


@main.command("report")
@_PARAMS_OPTION
@click.option("--run-id", default=None, help="Evaluate parent run to report on (default: outputs/evaluate's).")
@click.option("--latest", is_flag=True, help="The newest finished evaluate run in MLflow.")
@click.option("--out-dir", default=None, help="Where report.md, report.html and figures/ go (default: report.out_dir).")
def report_cmd(params_file: Path, run_id: str | None, latest: bool, out_dir: str | None) -> None:
    """Rebuild the comparison report (Markdown + HTML + PNG figures) from MLflow alone, and log it to MLflow."""
    from pipelines import report as stage

    if run_id and latest:
        raise click.UsageError("give at most one of --run-id and --latest")
    params = _data_sections(params_file, "report", None)
    manifest = _stage_run(stage.run, params, run_id=run_id, latest=latest, out_dir=out_dir)
    click.echo(f"report: {manifest['html']} (MLflow run {manifest['report_run_id']})")


# -- train: pre-training, fine-tuning and sweeps (the pipelines' own command lines) -------------------------

_PASS_THROUGH = {"ignore_unknown_options": True, "allow_extra_args": True, "help_option_names": []}


@main.group("train")
def train_group() -> None:
    """Pre-train, fine-tune and sweep (the same entry points as the DVC stages and `ray job submit`)."""


def _run_stage(module: str, args: tuple[str, ...]) -> None:
    import importlib

    sys.exit(importlib.import_module(module).main(list(args)))


@train_group.command("pretrain", context_settings=_PASS_THROUGH, add_help_option=False)
@click.argument("args", nargs=-1, type=click.UNPROCESSED)
def train_pretrain_cmd(args: tuple[str, ...]) -> None:
    """Pre-train one method (python -m pipelines.pretrain; --help lists its options)."""
    _run_stage("pipelines.pretrain", args)


@train_group.command("finetune", context_settings=_PASS_THROUGH, add_help_option=False)
@click.argument("args", nargs=-1, type=click.UNPROCESSED)
def train_finetune_cmd(args: tuple[str, ...]) -> None:
    """Fine-tune a pre-trained checkpoint on a held-out embodiment (python -m pipelines.finetune)."""
    _run_stage("pipelines.finetune", args)


@train_group.command("vlm", context_settings=_PASS_THROUGH, add_help_option=False)
@click.argument("args", nargs=-1, type=click.UNPROCESSED)
def train_vlm_cmd(args: tuple[str, ...]) -> None:
    """Pre-train the VLM alone on the simulator's questions (python -m pipelines.vlm_pretrain; docs/training.md)."""
    _run_stage("pipelines.vlm_pretrain", args)


@train_group.command("sweep", context_settings=_PASS_THROUGH, add_help_option=False)
@click.argument("args", nargs=-1, type=click.UNPROCESSED)
def train_sweep_cmd(args: tuple[str, ...]) -> None:
    """Run a sweep grid as one MLflow parent run with a child per trial (python -m pipelines.sweep)."""
    _run_stage("pipelines.sweep", args)


# -- retrain: scheduled retraining with a champion/challenger gate ------------------------------------------


@main.command("retrain")
@_PARAMS_OPTION
def retrain_cmd(params_file: Path) -> None:
    """Retrain when the data changed and promote the new model only when it passes the gate against the champion
    (python -m pipelines.retrain; run from the DVC project root). Exit codes: 0 no new data / promoted / rejected,
    1 failed, 2 bad params, 3 rejected with retrain.fail_on_rejection, 75 another retrain holds the lock."""
    from pipelines import retrain as stage

    sys.exit(stage.main(["--params", str(params_file)]))


if __name__ == "__main__":
    main()
