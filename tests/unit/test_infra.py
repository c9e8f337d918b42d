"""infra/: the Ray launcher YAML (Ray's own validator), the RayJob (a structural schema), every k8s manifest,
yamllint, the schedules (cron, systemd, CronJob, GitHub Actions), and the command lines lap/services builds."""

from __future__ import annotations

import configparser
import copy
import re
import shutil
import subprocess
from pathlib import Path

import jsonschema
import pytest
import ray
import yaml
from ray.autoscaler._private.util import prepare_config, validate_config
from yamllint import linter
from yamllint.config import YamlLintConfig

from lap.config import RayConfig, TrackingConfig
from lap.services import mlflow_server, ray_cluster

REPO = Path(__file__).resolve().parents[2]
INFRA = REPO / "infra"
RETRAIN = "lap retrain --params params.yaml"
NON_K8S = {"ray/cluster.yaml", "ray/runtime_env.yaml", "mlflow/docker-compose.yaml", "schedule/github-retrain.yml"}
YAMLLINT = "{extends: default, rules: {line-length: {max: 120}, document-start: disable, truthy: {check-keys: false}}}"


def _yaml_files() -> list[Path]:
    return sorted(p for p in INFRA.rglob("*") if p.suffix in (".yaml", ".yml"))


def _docs(path: Path) -> list[dict]:
    return [d for d in yaml.safe_load_all(path.read_text()) if d is not None]


# -- Ray cluster launcher --------------------------------------------------------------------------------


def test_launcher_yaml_passes_rays_validator() -> None:
    cfg = yaml.safe_load((INFRA / "ray/cluster.yaml").read_text())
    validate_config(prepare_config(copy.deepcopy(cfg)))  # the private API `ray up` uses (Ray pinned)
    broken = copy.deepcopy(cfg)
    del broken["available_node_types"]["gpu_worker"]["resources"]
    with pytest.raises(jsonschema.ValidationError, match="'resources' is a required property"):
        validate_config(prepare_config(broken))


def test_launcher_yaml_has_gpu_workers_storage_and_the_project() -> None:
    cfg = yaml.safe_load((INFRA / "ray/cluster.yaml").read_text())
    types = cfg["available_node_types"]
    assert cfg["head_node_type"] in types and types[cfg["head_node_type"]]["resources"] == {"CPU": 0}
    gpu = types["gpu_worker"]
    assert gpu["node_config"]["InstanceType"].startswith(("p4", "p5", "g5", "g6")) and gpu["max_workers"] >= 1
    assert cfg["docker"]["image"] == f"rayproject/ray:{ray.__version__}-py311-gpu"
    assert cfg["file_mounts"] == {"~/lap": "."}
    assert any("pip install" in c and "-e" in c for c in cfg["setup_commands"])
    mount = " ".join(cfg["initialization_commands"])
    assert "/mnt/cluster_storage" in mount and "lap/shards" in mount and "lap/ray_results" in mount
    assert any("/mnt/cluster_storage:/mnt/cluster_storage" in o for o in cfg["docker"]["run_options"])


def test_runtime_env_is_accepted_by_ray() -> None:
    from ray.runtime_env import RuntimeEnv

    env = yaml.safe_load((INFRA / "ray/runtime_env.yaml").read_text())
    assert set(env) <= {"working_dir", "excludes", "py_modules", "pip", "uv", "conda", "env_vars", "config"}
    RuntimeEnv(**env)  # type checks env_vars (str -> str) and the rest
    assert env["working_dir"] == "."
    # Ray matches excludes with gitignore rules: a bare `data/` would also drop the package lap/data/.
    import pathspec

    spec = pathspec.PathSpec.from_lines("gitwildmatch", env["excludes"])
    assert spec.match_file("data/sim/panda__lift/meta/info.json")
    assert spec.match_file("outputs/shards/manifest.json")
    assert not any(spec.match_file(p) for p in ("lap/data/loader.py", "lap/data/__init__.py", "params.yaml"))
    tracking = TrackingConfig()  # the server `make mlflow` starts
    assert env["env_vars"]["MLFLOW_TRACKING_URI"] == f"http://{tracking.server_host}:{tracking.server_port}"


# -- KubeRay RayJob: a structural schema after the KubeRay v1 API reference ------------------------------

_STR_MAP = {"type": "object", "additionalProperties": {"type": "string"}}  # rayStartParams: map[string]string
_POD_TEMPLATE = {
    "type": "object",
    "required": ["spec"],
    "properties": {
        "spec": {
            "type": "object",
            "required": ["containers"],
            "properties": {"containers": {"type": "array", "minItems": 1, "items": {"required": ["name", "image"]}}},
        }
    },
}
_WORKER_GROUP = {
    "type": "object",
    "additionalProperties": False,
    "required": ["groupName", "rayStartParams", "template"],
    "properties": {
        "groupName": {"type": "string", "minLength": 1},
        **{k: {"type": "integer", "minimum": 0} for k in ("replicas", "minReplicas", "maxReplicas", "numOfHosts")},
        "idleTimeoutSeconds": {"type": "integer", "minimum": 0},
        "rayStartParams": _STR_MAP,
        "template": _POD_TEMPLATE,
        "scaleStrategy": {"type": "object"},
        "suspend": {"type": "boolean"},
    },
}
_CLUSTER_SPEC = {
    "type": "object",
    "additionalProperties": False,
    "required": ["headGroupSpec"],
    "properties": {
        "rayVersion": {"type": "string", "pattern": r"^\d+\.\d+\.\d+$"},
        "enableInTreeAutoscaling": {"type": "boolean"},
        "autoscalerOptions": {"type": "object"},
        "authOptions": {"type": "object", "properties": {"mode": {"enum": ["disabled", "token"]}}},
        "headServiceAnnotations": _STR_MAP,
        "gcsFaultToleranceOptions": {"type": "object"},
        "managedBy": {"type": "string"},
        "suspend": {"type": "boolean"},
        "headGroupSpec": {
            "type": "object",
            "additionalProperties": False,
            "required": ["rayStartParams", "template"],
            "properties": {
                "rayStartParams": _STR_MAP,
                "template": _POD_TEMPLATE,
                "serviceType": {"enum": ["ClusterIP", "NodePort", "LoadBalancer"]},
                "headService": {"type": "object"},
                "enableIngress": {"type": "boolean"},
            },
        },
        "workerGroupSpecs": {"type": "array", "items": _WORKER_GROUP},
    },
}
RAYJOB_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "type": "object",
    "required": ["apiVersion", "kind", "metadata", "spec"],
    "properties": {
        "apiVersion": {"const": "ray.io/v1"},
        "kind": {"const": "RayJob"},
        "metadata": {"type": "object", "required": ["name"]},
        "spec": {
            "type": "object",
            "additionalProperties": False,
            "required": ["entrypoint"],
            "oneOf": [{"required": ["rayClusterSpec"]}, {"required": ["clusterSelector"]}],
            "properties": {
                "entrypoint": {"type": "string", "minLength": 1},
                "runtimeEnvYAML": {"type": "string"},
                "jobId": {"type": "string"},
                "submissionMode": {"enum": ["K8sJobMode", "HTTPMode", "InteractiveMode", "SidecarMode"]},
                "entrypointNumCpus": {"type": "number", "minimum": 0},
                "entrypointNumGpus": {"type": "number", "minimum": 0},
                "entrypointResources": {"type": "string"},
                "shutdownAfterJobFinishes": {"type": "boolean"},
                "ttlSecondsAfterFinished": {"type": "integer", "minimum": 0},
                "activeDeadlineSeconds": {"type": "integer", "minimum": 1},
                "backoffLimit": {"type": "integer", "minimum": 0},
                "suspend": {"type": "boolean"},
                "managedBy": {"type": "string"},
                "metadata": _STR_MAP,
                "clusterSelector": _STR_MAP,
                "submitterPodTemplate": _POD_TEMPLATE,
                "submitterConfig": {"type": "object"},
                "deletionStrategy": {"type": "object"},
                "rayClusterSpec": _CLUSTER_SPEC,
            },
        },
    },
}


def _rayjob() -> dict:
    (doc,) = _docs(INFRA / "kuberay/rayjob.yaml")
    return doc


def _pod_specs(job: dict) -> list[dict]:
    cluster = job["spec"]["rayClusterSpec"]
    return [cluster["headGroupSpec"]["template"]["spec"]] + [g["template"]["spec"] for g in cluster["workerGroupSpecs"]]


def test_rayjob_matches_the_kuberay_schema() -> None:
    job = _rayjob()
    jsonschema.validate(job, RAYJOB_SCHEMA)
    for mutate, message in [
        (lambda j: j["spec"].update(shutdownAfterJobFinish=True), "Additional properties"),
        (lambda j: j["spec"]["rayClusterSpec"]["headGroupSpec"]["rayStartParams"].update({"num-cpus": 0}), "string"),
        (lambda j: j["spec"].update(submissionMode="K8sMode"), "is not one of"),
    ]:
        bad = copy.deepcopy(job)
        mutate(bad)
        with pytest.raises(jsonschema.ValidationError, match=message):
            jsonschema.validate(bad, RAYJOB_SCHEMA)


def test_rayjob_runs_pretrain_with_storage_and_tracking() -> None:
    job = _rayjob()
    spec = job["spec"]
    assert spec["entrypoint"].startswith("python -m pipelines.pretrain")
    assert spec["rayClusterSpec"]["rayVersion"] == ray.__version__
    runtime_env = yaml.safe_load(spec["runtimeEnvYAML"])
    assert runtime_env["env_vars"]["MLFLOW_TRACKING_URI"] == "http://mlflow.mlops.svc.cluster.local:5000"
    claims = {
        d["metadata"]["name"] for d in _docs(INFRA / "kuberay/storage.yaml") if d["kind"] == "PersistentVolumeClaim"
    }
    for pod in _pod_specs(job):
        volumes = {v["name"]: v for v in pod["volumes"]}
        for container in pod["containers"]:
            mounts = {m["name"]: m["mountPath"] for m in container["volumeMounts"]}
            assert mounts["lap-storage"] == "/mnt/cluster_storage"
            assert set(mounts) <= set(volumes), f"{container['name']} mounts an undeclared volume"
        assert volumes["lap-storage"]["persistentVolumeClaim"]["claimName"] in claims
    (pvc,) = [d for d in _docs(INFRA / "kuberay/storage.yaml") if d["kind"] == "PersistentVolumeClaim"]
    assert pvc["spec"]["accessModes"] == ["ReadWriteMany"]


# -- every Kubernetes manifest, and yamllint over all of infra/ -------------------------------------------


def test_every_k8s_manifest_has_api_version_kind_and_name() -> None:
    kinds = []
    for path in _yaml_files():
        rel = path.relative_to(INFRA).as_posix()
        if rel in NON_K8S:
            continue
        for doc in _docs(path):
            assert isinstance(doc.get("apiVersion"), str) and doc["apiVersion"], f"{rel}: apiVersion missing"
            assert isinstance(doc.get("kind"), str) and doc["kind"], f"{rel}: kind missing"
            assert re.fullmatch(r"[a-z0-9]([-a-z0-9.]*[a-z0-9])?", doc["metadata"]["name"]), f"{rel}: bad name"
            kinds.append(doc["kind"])
    assert {"RayJob", "PersistentVolumeClaim", "Deployment", "Service", "CronJob", "Namespace"} <= set(kinds)


def test_yamllint_is_clean() -> None:
    conf = YamlLintConfig(YAMLLINT)
    problems = [
        f"{p.relative_to(REPO)}:{e.line}: {e.message}" for p in _yaml_files() for e in linter.run(p.read_text(), conf)
    ]
    assert problems == []
    assert list(linter.run("a: [1,2]\n", conf)), "yamllint should flag missing spaces after commas"


# -- MLflow production settings ----------------------------------------------------------------------------


def test_compose_variables_are_all_in_the_env_example() -> None:
    compose = (INFRA / "mlflow/docker-compose.yaml").read_text()
    used = set(re.findall(r"(?<!\$)\$\{(\w+)\}", compose))
    example = (INFRA / "mlflow/mlflow.env.example").read_text()
    defined = {line.split("=", 1)[0] for line in example.splitlines() if re.match(r"^\w+=", line)}
    assert used and used <= defined, f"undefined in mlflow.env.example: {used - defined}"
    services = yaml.safe_load(compose)["services"]
    assert {"postgres", "mlflow"} <= set(services)
    backend = re.search(r"^MLFLOW_BACKEND_STORE_URI=(.*)$", example, re.M).group(1)
    assert backend.startswith("postgresql") and "MLFLOW_ARTIFACTS_DESTINATION=s3://" in example


# -- schedules ---------------------------------------------------------------------------------------------

_CRON_RANGES = [(0, 59), (0, 23), (1, 31), (1, 12), (0, 7)]


def _valid_cron_field(field: str, low: int, high: int) -> bool:
    for item in field.split(","):
        m = re.fullmatch(r"(\*|(\d+)(?:-(\d+))?)(?:/(\d+))?", item)
        if not m:
            return False
        start, end, step = m.group(2), m.group(3), m.group(4)
        values = [int(v) for v in (start, end) if v is not None]
        if any(not low <= v <= high for v in values) or (step is not None and int(step) == 0):
            return False
        if end is not None and int(end) < int(start):
            return False
    return True


def valid_cron(expr: str) -> bool:
    fields = expr.split()
    return len(fields) == 5 and all(
        _valid_cron_field(f, lo, hi) for f, (lo, hi) in zip(fields, _CRON_RANGES, strict=True)
    )


def test_cron_validator_rejects_bad_lines() -> None:
    assert valid_cron("30 2 * * 1") and valid_cron("*/15 0-6 1,15 * 1-5")
    assert not valid_cron("60 2 * * *") and not valid_cron("30 2 * *") and not valid_cron("30 2 * * mon-")


def test_cron_entry() -> None:
    lines = [ln for ln in (INFRA / "schedule/lap-retrain.cron").read_text().splitlines() if ln.strip() and ln[0] != "#"]
    env = [ln for ln in lines if re.match(r"^[A-Z_]+=", ln)]
    jobs = [ln for ln in lines if ln not in env]
    assert len(jobs) == 1 and {ln.split("=")[0] for ln in env} >= {"SHELL", "PATH"}
    fields = jobs[0].split(None, 6)
    assert valid_cron(" ".join(fields[:5])), jobs[0]
    assert fields[5] == "lap"  # /etc/cron.d format: a user column
    assert "flock -n /tmp/lap-retrain.lock" in fields[6] and RETRAIN in fields[6]


def _unit(name: str) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=True, interpolation=None)
    parser.optionxform = str  # systemd keys are case-sensitive
    parser.read_string((INFRA / "schedule" / name).read_text())
    return parser


def test_systemd_service_and_timer() -> None:
    service, timer = _unit("lap-retrain.service"), _unit("lap-retrain.timer")
    assert service.sections() == ["Unit", "Service"]
    assert service["Service"]["Type"] == "oneshot"
    exec_start = service["Service"]["ExecStart"]
    assert exec_start.startswith("/usr/bin/flock -n /tmp/lap-retrain.lock ") and exec_start.endswith(RETRAIN)
    assert "PrivateTmp" not in service["Service"]  # the lock file is shared with the cron entry
    assert timer.sections() == ["Unit", "Timer", "Install"]
    assert timer["Timer"]["Unit"] == "lap-retrain.service" and timer["Timer"]["Persistent"] == "true"
    assert timer["Install"]["WantedBy"] == "timers.target"
    assert re.fullmatch(r"\*-\*-\* \d\d:\d\d:\d\d", timer["Timer"]["OnCalendar"])


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_accepts_the_calendar() -> None:
    calendar = _unit("lap-retrain.timer")["Timer"]["OnCalendar"]
    subprocess.run(["systemd-analyze", "calendar", calendar], check=True, capture_output=True, timeout=30)


def test_k8s_cronjob() -> None:
    (job,) = _docs(INFRA / "schedule/k8s-cronjob.yaml")
    assert job["apiVersion"] == "batch/v1" and job["kind"] == "CronJob"
    assert valid_cron(job["spec"]["schedule"]) and job["spec"]["concurrencyPolicy"] == "Forbid"
    pod = job["spec"]["jobTemplate"]["spec"]["template"]["spec"]
    assert pod["restartPolicy"] == "Never"
    (container,) = pod["containers"]
    command = " ".join(container["command"] + container["args"])
    assert "flock -n" in command and RETRAIN in command and container["workingDir"] == "/opt/lap"


def test_github_workflow() -> None:
    flow = yaml.safe_load((INFRA / "schedule/github-retrain.yml").read_text())
    triggers = flow.get("on", flow.get(True))  # YAML 1.1 reads a bare `on` key as true
    assert [valid_cron(s["cron"]) for s in triggers["schedule"]] == [True] and "workflow_dispatch" in triggers
    assert flow["concurrency"]["cancel-in-progress"] is False
    (job,) = flow["jobs"].values()
    checkout = next(s for s in job["steps"] if s.get("uses", "").startswith("actions/checkout@"))
    assert checkout["with"]["fetch-depth"] == 0
    assert any(RETRAIN in s.get("run", "") for s in job["steps"])


# -- the command lines lap/services builds ---------------------------------------------------------------------


def test_mlflow_server_command(tmp_path: Path) -> None:
    cmd = mlflow_server.server_command(tmp_path, host="127.0.0.1", port=5123, workers=1)
    joined = " ".join(cmd)
    assert f"--backend-store-uri sqlite:///{tmp_path.resolve()}/mlflow.db" in joined
    assert f"--artifacts-destination {tmp_path.resolve()}/artifacts" in joined
    assert "--host 127.0.0.1 --port 5123 --workers 1" in joined
    assert mlflow_server.server_env({})["MLFLOW_SERVER_ENABLE_JOB_EXECUTION"] == "false"


def test_ray_head_command() -> None:
    cfg = RayConfig(num_cpus=2, object_store_memory_mb=512, temp_dir="/tmp/lap-ray-x")
    cmd = ray_cluster.head_command(cfg)
    assert cmd[1:4] == ["start", "--head", "--block"]
    for flag in ("--dashboard-host=127.0.0.1", "--num-cpus=2", "--disable-usage-stats", "--port=6379"):
        assert flag in cmd
    assert f"--object-store-memory={512 * 1024 * 1024}" in cmd and "--temp-dir=/tmp/lap-ray-x" in cmd
    assert cfg.jobs_address == "http://127.0.0.1:8265"


def test_ray_auth_env(tmp_path: Path) -> None:
    token = tmp_path / "token"
    auto = RayConfig(auth_token_path=str(token))
    assert "RAY_AUTH_MODE" not in ray_cluster.auth_env(auto, {})  # no token: Ray starts without auth
    token.write_text("abc")
    assert ray_cluster.auth_env(auto, {})["RAY_AUTH_MODE"] == "token"  # Ray would enable it: the CLI must match
    assert ray_cluster.auth_env(auto, {"RAY_AUTH_MODE": "disabled"})["RAY_AUTH_MODE"] == "disabled"
    assert ray_cluster.auth_env(RayConfig(auth_mode="disabled"), {})["RAY_AUTH_MODE"] == "disabled"
    assert ray_cluster.auth_headers(auto, ray_cluster.auth_env(auto, {})) == {"Authorization": "Bearer abc"}

    fresh = RayConfig(auth_mode="token", auth_token_path=str(tmp_path / "new" / "token"))
    env = ray_cluster.auth_env(fresh, {})
    assert env["RAY_AUTH_TOKEN_PATH"] == str(tmp_path / "new" / "token")
    path = ray_cluster.ensure_token(fresh, env)
    assert path is not None and re.fullmatch(r"[0-9a-f]{64}", path.read_text())
    assert path.stat().st_mode & 0o777 == 0o600
    assert ray_cluster.ensure_token(fresh, env) == path and ray_cluster.ensure_token(auto, {}) is None
