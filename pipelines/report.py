"""DVC stage `report`: the comparison report (Markdown + static HTML + PNG figures), from MLflow alone.

    python -m pipelines.report [--params params.yaml] [--run-id ID | --latest] [--out-dir DIR]

Which evaluate run: --run-id, else --latest (the newest finished evaluate parent run in the
<prefix>-evaluate experiment), else the parent run named in <report.evaluate_dir>/manifest.json.
Everything in the report is read back from that run and its children in MLflow (lap/eval/report.py),
so the same command rebuilds it on any machine that reaches the tracking store. The report folder is
logged as the artifacts of a run in <prefix>-report, and the evaluate run is tagged with its id.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import Any

from lap.config import Params, TrackingConfig
from lap.eval.report import latest_parent_run, load_report_data, write_report
from lap.tracking import create_run, experiment_name, make_client, run_name, run_tags
from pipelines._stage import entry_point, stage_params, stage_parser

logger = logging.getLogger("pipelines.report")


def ui_url(params: Params, tracking_uri: str) -> str:
    """Where the run links point: report.ui_url, an http(s) tracking URI, else `lap mlflow` on this store."""
    if params.report.ui_url:
        return params.report.ui_url
    if tracking_uri.startswith(("http://", "https://")):
        return tracking_uri
    t = params.tracking
    return f"http://{t.server_host}:{t.server_port}"


def parent_run_id(params: Params, client: Any, *, run_id: str | None, latest: bool) -> str:
    if run_id:
        return run_id
    if latest:
        return latest_parent_run(client, experiment_name(params.tracking, "evaluate"))
    manifest = Path(params.report.evaluate_dir) / "manifest.json"
    if not manifest.is_file():
        raise ValueError(f"{manifest}: missing; run the evaluate stage, or pass --run-id / --latest")
    found = json.loads(manifest.read_text()).get("parent_run_id")
    if not found:
        raise ValueError(f"{manifest}: no parent_run_id (was tracking disabled when the evaluate stage ran?)")
    return found


def _log(tracking: TrackingConfig, client: Any, parent: str, out: Path, preset: str) -> str:
    tags = run_tags(method="comparison", preset=preset, stage="report", dataset="", evaluate_run_id=parent)
    run_id = create_run(tracking, run_name("report", preset, parent[:12]), tags, run_key=f"report.{parent}")
    client.log_artifacts(run_id, str(out), "report")
    client.set_terminated(run_id, "FINISHED")
    client.set_tag(parent, "report_run_id", run_id)
    return run_id


def run(params: Params, *, run_id: str | None = None, latest: bool = False, out_dir: str | None = None) -> dict:
    """Rebuild the report of one evaluate run from MLflow; returns the written paths and run ids."""
    if not params.tracking.enabled:
        raise ValueError("tracking.enabled is false: the report is built from MLflow runs")
    client = make_client(params.tracking)
    parent = parent_run_id(params, client, run_id=run_id, latest=latest)
    data = load_report_data(client, parent)
    out = Path(out_dir or params.report.out_dir)
    paths = write_report(data, out, title=params.report.title, ui_url=ui_url(params, client.tracking_uri))
    preset = data.analyses.get("config", {}).get("preset", "")
    report_run = _log(params.tracking, client, parent, out, preset)
    manifest = {"evaluate_run_id": parent, "report_run_id": report_run, **{k: str(v) for k, v in paths.items()}}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return manifest


@entry_point(logger)
def main(argv: list[str] | None = None) -> None:
    parser = stage_parser("report", __doc__, executors=None)
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--run-id", default=None, help="evaluate parent run to report on")
    which.add_argument("--latest", action="store_true", help="the newest finished evaluate run in MLflow")
    parser.add_argument("--out-dir", default=None, help="override report.out_dir")
    args = parser.parse_args(argv)
    manifest = run(stage_params(args)[0], run_id=args.run_id, latest=args.latest, out_dir=args.out_dir)
    logger.info("report: %s (MLflow run %s)", manifest["html"], manifest["report_run_id"])


if __name__ == "__main__":
    sys.exit(main())
