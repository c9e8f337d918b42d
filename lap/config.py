"""Validated configuration: one frozen pydantic model per params.yaml section, gathered into `Params`.

The sections of the lower packages live beside what they configure and are re-exported here: language_action
(lap/language_action/config.py), fetch, data, stats, shards and loader (lap/data/config.py), sim
(lap/sim/config.py), model and its presets (lap/model/config.py); their base is lap/sections.py. Those packages
never import this module. The sections here belong to the layers above them (training, evaluation, serving,
tracking, retraining, profiles).

Every section forbids unknown keys, so a typo in params.yaml is an error that names the key path
(`language_action.rotation_step_deg: must be > 0, got -5`) rather than a silently ignored value.
Each stage reads only its own section.

The models are the one source of defaults: params.yaml holds the same values except the declared
DEFAULT_OVERRIDES (tests/unit/test_config_defaults.py), values that must be equal are checked (EQUAL_KEYS), and
`lap config dump` renders the defaults as a commented params file (dump_defaults).
"""

from __future__ import annotations

import re
import textwrap
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import (
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from lap import PROJECT_NAME
from lap.data.config import (  # noqa: F401 (re-exported: params sections of lap.data)
    DataConfig,
    FetchConfig,
    FetchSource,
    LoaderConfig,
    ShardsConfig,
    SourceConfig,
    StatsConfig,
)
from lap.language_action.config import LanguageActionConfig
from lap.methods import pi05_fast, registry
from lap.model.config import (  # noqa: F401 (re-exported)
    DecoderConfig,
    ModelConfig,
    ModelVariant,
    VisionConfig,
    preset_dump,
)
from lap.sections import ConfigError, FieldError, Section, deep_merge  # noqa: F401 (re-exported)
from lap.sim.config import (  # noqa: F401 (re-exported)
    ClosedLoopConfig,
    DemoNoiseConfig,
    SimConfig,
    check_arms_and_tasks,
    check_fps,
)
from lap.sim.embodiments import HELD_OUT_ARMS

# --------------------------------------------------------------------------------------------------
# tracking: MLflow tracking store, experiment naming, model registry and the local server
# --------------------------------------------------------------------------------------------------


class TrackingConfig(Section):
    enabled: bool = True
    """Log to MLflow at all. When false every Tracker call is a no-op."""
    uri: str | None = None
    """Tracking URI. None: $MLFLOW_TRACKING_URI, else the local SQLite store under store_dir."""
    store_dir: str = "mlflow"
    """Local store: mlflow.db and artifacts/ live here (relative paths are taken from the working directory)."""
    experiment_prefix: str = Field(PROJECT_NAME, min_length=1)
    """Experiments are `<prefix>-<stage>` (lap-pretrain, lap-finetune, ...), so LAP and baselines share one."""
    registered_model: str = Field("lap-policy", min_length=1)
    """Model registry name that carries the champion / challenger / previous-champion aliases."""
    log_system_metrics: bool = True
    """Sample CPU, memory, disk and network (psutil) into system/* metrics on rank 0."""
    system_metrics_interval_s: float = Field(10.0, gt=0)
    """Seconds between system-metric samples."""
    server_host: str = "127.0.0.1"
    """`lap mlflow` binds here; keep loopback unless a proxy with auth sits in front."""
    server_port: int = Field(5000, ge=1, le=65535)
    """`lap mlflow` listens here."""
    server_workers: int = Field(1, ge=1)
    """uvicorn workers of `lap mlflow`; one is enough for SQLite (each worker opens its own engine)."""


# --------------------------------------------------------------------------------------------------
# ray: the local Ray head (`lap ray start`) and the Jobs API address for `ray job submit`
# --------------------------------------------------------------------------------------------------


class RayConfig(Section):
    address: str | None = None
    """Jobs API address for `ray job submit`. None: the local head, http://<dashboard_host>:<dashboard_port>."""
    dashboard_host: str = "127.0.0.1"
    """Dashboard and Jobs API bind address; loopback keeps job submission off the network."""
    num_cpus: int | None = Field(None, ge=1)
    """CPUs the head offers. None: every core of this machine."""
    num_gpus: int | None = Field(None, ge=0)
    """GPUs the head offers. None: what Ray detects."""
    port: int = Field(6379, ge=1, le=65535)
    """GCS port of the head."""
    dashboard_port: int = Field(8265, ge=1, le=65535)
    """Dashboard and Jobs API port."""
    client_server_port: int = Field(10001, ge=1, le=65535)
    """Ray Client server port."""
    temp_dir: str = "/tmp/lap-ray"
    """Ray's session directory root; keep it short (Unix socket paths are limited to 107 characters)."""
    auth_mode: Literal["auto", "token", "disabled"] = "auto"
    """Token auth: auto = on when a token exists (Ray's own rule), token = always (made if missing), disabled."""
    auth_token_path: str | None = None
    """Token file. None: Ray's default, ~/.ray/auth_token (or $RAY_AUTH_TOKEN / $RAY_AUTH_TOKEN_PATH)."""
    object_store_memory_mb: int | None = Field(None, ge=80)
    """Object store size. None: Ray's default (30% of memory)."""
    start_timeout_s: float = Field(90.0, gt=0)
    """How long `lap ray start` waits for the dashboard to answer."""

    @property
    def jobs_address(self) -> str:
        """Where `ray job submit` and JobSubmissionClient connect."""
        return self.address or f"http://{self.dashboard_host}:{self.dashboard_port}"


# --------------------------------------------------------------------------------------------------
# serve: the websocket policy server (openpi protocol), its speed options and safety limits
# --------------------------------------------------------------------------------------------------


class SafetyConfig(Section):
    """Limits every served action chunk is checked against before it leaves the server (robot base frame)."""

    mode: Literal["clip", "reject"] = "clip"
    """clip: actions past a limit are moved onto it (counts in the response's `safety`); reject: the request
    fails with an `unsafe_action` error and no actions are sent."""
    max_step_translation_m: float | None = Field(0.05, gt=0)
    """Largest position change between consecutive actions of a chunk (the first one from the current pose), m.
    None: no limit."""
    max_step_rotation_deg: float | None = Field(20.0, gt=0)
    """Largest rotation between consecutive actions (angle of R_{k-1}^T R_k), degrees. None: no limit."""
    workspace_min: tuple[float, float, float] | None = (-1.0, -1.0, -0.3)
    """Lower corner of the box every target position must stay in (m, base frame). None: no box."""
    workspace_max: tuple[float, float, float] | None = (1.0, 1.0, 1.5)
    """Upper corner of that box (m, base frame); set both corners or neither."""

    @model_validator(mode="after")
    def _box(self) -> SafetyConfig:
        lo, hi = self.workspace_min, self.workspace_max
        if (lo is None) != (hi is None):
            raise FieldError("workspace_max", "set both workspace_min and workspace_max, or neither")
        if lo is not None and not all(a < b for a, b in zip(lo, hi, strict=True)):
            raise FieldError(
                "workspace_min", f"workspace_min {list(lo)} must lie below workspace_max {list(hi)} on every axis"
            )
        return self


class RobotConfig(Section):
    """A joint-commanded arm served in joint space (lap/serve/ik.py): requests carry its joint positions, answers
    its joint-position targets, solved by inverse kinematics from the model file."""

    model: str = Field(min_length=1)
    """MJCF (.xml) or URDF (.urdf) file of the arm; relative paths start at the working directory. Meshes are not
    needed (geometry is dropped before compiling)."""
    end_effector: str = Field(min_length=1)
    """Site, else body (a URDF link), whose frame the policy moves: the tool point the training data's poses
    described."""
    joints: tuple[str, ...] = Field(min_length=1)
    """Model joints (hinge or slide) in the order requests send them and answers return them; every other joint
    of the model is frozen at its reference position."""
    base: str | None = None
    """Body whose frame is the robot base frame of the poses. None: the parent of the body of the first joint
    from the root."""
    fps: float = Field(gt=0)
    """Control rate of the chunk's steps (the rate the client executes the joint targets at), Hz."""
    max_joint_velocity: tuple[float, ...] = Field(min_length=1)
    """Largest speed of each joint (rad/s hinge, m/s slide), in `joints` order; model files carry none that
    mujoco reads (URDF's <limit velocity> is dropped), so it is stated here."""
    velocity_limit_scale: float = Field(1.0, gt=0, le=1)
    """Fraction of max_joint_velocity the targets may use: a step moves a joint by at most
    scale * max_joint_velocity / fps."""
    iterations: int = Field(20, ge=1)
    """Most QP iterations (mink.solve_ik) per chunk step; a step stops early within the tolerances."""
    damping: float = Field(1e-3, gt=0)
    """Levenberg-Marquardt damping of the end-effector task (mink.FrameTask lm_damping), against jumps near
    singularities."""
    orientation_cost: float = Field(1.0, ge=0)
    """Weight of the rotation error against the position error (1 per m, per rad); lower it for a 5-DoF arm
    that cannot reach every orientation, 0 tracks positions only."""
    position_tolerance_m: float = Field(5e-4, gt=0)
    """A step stops iterating when its position error is below this (and the rotation's below its tolerance)."""
    rotation_tolerance_deg: float = Field(0.5, gt=0)
    """Rotation-error part of the stopping rule, degrees."""
    joint_limit_tolerance: float = Field(0.02, ge=0)
    """How far (rad or m) a request's joint position may lie past a limit (calibration, sag) and still be
    accepted; it is clipped into the limits as the solve's start. Farther: bad_request."""

    @model_validator(mode="after")
    def _one_velocity_per_joint(self) -> RobotConfig:
        if len(self.max_joint_velocity) != len(self.joints):
            raise FieldError(
                "max_joint_velocity",
                f"expected one speed per joint ({len(self.joints)}: {', '.join(self.joints)}), "
                f"got {len(self.max_joint_velocity)}",
            )
        if not all(v > 0 for v in self.max_joint_velocity):
            raise FieldError("max_joint_velocity", f"speeds must be positive, got {list(self.max_joint_velocity)}")
        if len(set(self.joints)) != len(self.joints):
            raise FieldError("joints", f"each joint must be named once, got {list(self.joints)}")
        return self


class ServeConfig(Section):
    host: str = "127.0.0.1"
    """Bind address; loopback by default. Another address needs a token (see allow_remote_without_token)."""
    port: int = Field(8000, ge=0, le=65535)
    """TCP port of the websocket and of GET /healthz (openpi's default 8000); 0 picks a free one."""
    token_env: str = Field("LAP_SERVE_TOKEN", min_length=1)
    """Environment variable holding the bearer token clients must send (Authorization: Bearer or Api-Key);
    unset or empty: no authentication. Tokens never live in params.yaml."""
    allow_remote_without_token: bool = False
    """Permit binding a non-loopback address with no token (anyone on the network could drive the robot)."""
    max_message_mb: float = Field(4.0, gt=0)
    """Largest request frame; a bigger one closes the connection with code 1009 (message too big)."""
    max_clients: int = Field(8, ge=1)
    """Open connections at most; more are refused at the handshake with HTTP 503."""
    idle_timeout_s: float | None = Field(300.0, gt=0)
    """A connection that sends no valid request for this long is closed (code 1000, reason "idle ...") and frees
    its slot, so idle or junk-sending clients cannot hold every slot; a client paused longer reconnects. Frames
    answered with bad_request do not count as activity. None: never."""
    max_invalid_requests: int | None = Field(16, ge=1)
    """A connection whose last this-many requests in a row were all bad_request (junk, undecodable frames) is
    closed with code 1008. None: never. At max_clients, a new client also takes the slot of a connection whose
    last request was invalid."""
    max_queued_frames: int = Field(2, ge=1)
    """Frames a connection may have received but not yet answered (websockets' max_queue); past it the server
    stops reading that socket (TCP back-pressure). Received data is bounded by about max_clients x
    (max_queued_frames + 2) x max_message_mb."""
    handshake_timeout_s: float = Field(5.0, gt=0)
    """A TCP connection must complete the websocket handshake within this; also how long a close waits for
    the peer's close frame."""
    max_pending_handshakes: int = Field(16, ge=1)
    """Connections in their handshake at once; one more drops the oldest (silent sockets cannot starve a
    good client, whose handshake takes milliseconds)."""
    keepalive_s: float | None = Field(10.0, gt=0)
    """Ping every client this often; one that does not answer a ping within as long is dropped. None: no pings."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where the model runs; auto: cuda when available."""
    compute_dtype: Literal["auto", "float32", "bfloat16"] = "auto"
    """Matmul dtype; auto: bfloat16 on cuda, the checkpoint's setting on cpu (bfloat16 with bf16 weights)."""
    weights_dtype: Literal["auto", "float32", "bfloat16"] = "auto"
    """Parameter dtype; auto: bfloat16 when the matmuls run in bfloat16 on cuda (halves the weight reads),
    else float32. bfloat16 on cpu halves the parameters' memory (docs/scaling.md measures lap-3b's) and needs
    bf16 matmuls."""
    compile: bool = False
    """torch.compile each joint layer and the vision tower at start-up (GPU option)."""
    compile_mode: Literal["default", "reduce-overhead", "max-autotune-no-cudagraphs"] = "default"
    """torch.compile mode; reduce-overhead adds CUDA graphs (fixed shapes: use with max_batch_size 1)."""
    use_ema: bool = True
    """Serve the EMA weights of the checkpoint (the raw weights when false or when it has none)."""
    num_steps: int = Field(10, ge=1)
    """Euler steps of the flow from noise to actions (reference: 10)."""
    rtc_beta: float = Field(5.0, ge=0)
    """Real-time chunking's guidance clip beta: the largest weight c(t) = min(beta, ...) of the pull toward the
    previous chunk on each Euler step of a request with an `rtc` field (lap/model/guidance.py; 5, the paper's,
    is lap.model.guidance.DEFAULT_BETA). 0: no guidance. Requests without `rtc` are unaffected."""
    use_cache: bool = True
    """Encode the prefix (images + prompt) once per request and denoise against its key/value cache."""
    decode_text: bool = False
    """Also decode the language-action text greedily (adds a forward per token) and return it as `text`."""
    allow_request_decode_text: bool = False
    """Let a request switch text decoding on (`decode_text: true`) when decode_text is false; refused
    (bad_request) otherwise: it is the most expensive path. A request may always switch it off."""
    max_new_tokens: int = Field(64, ge=1)
    """Longest decoded text, in tokens."""
    default_frame: Literal["base", "end_effector"] = "base"
    """Frame named in the prompt when a request has no frame_description (the DROID client sends none)."""
    jpeg_quality: int = Field(95, ge=1, le=100)
    """Camera images are JPEG-coded as the shards store them, so the model sees what it trained on; must equal
    shards.jpeg_quality (EQUAL_KEYS)."""
    seed: int = 0
    """Seed of the server's noise stream (a request may fix its own with `noise_seed`)."""
    max_batch_size: int = Field(1, ge=1)
    """Concurrent requests run as one batch, up to this many; 1 turns batching off."""
    batch_timeout_ms: float = Field(2.0, ge=0)
    """How long the first request of a batch waits for others."""
    warmup: bool = True
    """Run one inference at start-up (allocation, compilation) before accepting clients."""
    safety: SafetyConfig = SafetyConfig()
    """Per-step and workspace limits on the served actions."""
    robot: RobotConfig | None = None
    """Serve in joint space: requests send this arm's joint positions, answers carry joint-position targets
    (inverse kinematics, docs/your-robot.md). None: end-effector serving (the 10-D state in, [H, 7] out)."""

    @model_validator(mode="after")
    def _weights_match_matmuls(self) -> ServeConfig:
        if self.weights_dtype == "bfloat16" and self.compute_dtype == "float32":
            raise FieldError(
                "weights_dtype", "weights_dtype bfloat16 needs compute_dtype bfloat16 or auto, not float32"
            )
        return self


# --------------------------------------------------------------------------------------------------
# pretrain / finetune / sweep: optimizer, schedule, EMA, parallelism, Ray Train, checkpoints, grids
# --------------------------------------------------------------------------------------------------


class OptimConfig(Section):
    """AdamW with global-norm clipping and a warmup-then-constant schedule (reference section 6.5)."""

    lr: float = Field(1e-4, gt=0)
    """Peak learning rate (paper and reference: 1e-4)."""
    warmup_steps: int = Field(5000, ge=0)
    """Linear warmup from lr / (warmup_steps + 1) to lr, as optax's warmup_cosine_decay (reference: 5000)."""
    schedule: Literal["constant", "cosine"] = "constant"
    """After warmup: constant at lr (the reference, whose cosine ends at the peak) or a cosine down to end_lr."""
    decay_steps: int | None = Field(None, gt=0)
    """cosine: the step at which the decay reaches end_lr. None: the run's num_steps."""
    end_lr: float = Field(0.0, ge=0)
    """cosine: the final learning rate."""
    betas: tuple[float, float] = (0.9, 0.95)
    """AdamW (b1, b2) (reference: 0.9, 0.95)."""
    eps: float = Field(1e-8, gt=0)
    """AdamW epsilon."""
    weight_decay: float = Field(1e-4, ge=0)
    """Decoupled weight decay on every parameter, as the reference's optax.adamw (1e-4)."""
    clip_grad_norm: float | None = Field(1.0, gt=0)
    """Global gradient-norm clipping before the update (reference: 1.0). None: no clipping."""

    @field_validator("betas")
    @classmethod
    def _betas_in_range(cls, betas: tuple[float, float]) -> tuple[float, float]:
        if not all(0 <= b < 1 for b in betas):
            raise ValueError(f"both betas must lie in [0, 1), got {list(betas)}")
        return betas


EMA_START_FRACTION = 0.25
"""Derived ema.start_step: this fraction of the run."""
EMA_HORIZONS_AFTER_START = 5.0
"""Derived ema.decay: the EMA horizon 1 / (1 - decay) is the steps after start_step over this, so the weights
at start_step keep e^-5 (< 1%) of the final EMA and its last horizon (15% of the run) ~63%."""
EMA_MAX_DERIVED_DECAY = 0.999
"""Derived ema.decay never exceeds the reference's 0.999 (a 1,000-step horizon)."""


class EmaConfig(Section):
    """Exponential moving average of the weights; checkpoints export it as the inference weights.

    Unset `decay` and `start_step` are derived from the run's length (`resolve`), so that most of the EMA
    comes from the last part of the run at every budget; set values are checked against it (TrainConfig)."""

    enabled: bool = True
    """Keep an EMA of the weights (reference: yes; evaluation and serving use it)."""
    decay: float | None = Field(None, ge=0, lt=1)
    """EMA decay (reference: 0.999). None: min(0.999, 1 - 5 / (num_steps - start_step)), a horizon of a fifth of
    the steps after start_step. Its horizon 1 / (1 - decay) may not exceed num_steps - start_step."""
    start_step: int | None = Field(None, ge=0)
    """constant: the EMA equals the weights before this step and decays from it on. cosine_delayed: frozen at
    the initial weights before it, restarted from the current weights at it (the paper: 5000).
    None: a quarter of num_steps."""
    schedule: Literal["constant", "cosine_delayed"] = "constant"
    """constant decay after start_step, or the reference's ramp decay * (1 - cos(pi p)) / 2 with
    p = (step - start_step) / (num_steps - start_step)."""

    def resolve(self, num_steps: int) -> EmaConfig:
        """This config with decay and start_step set: derived from `num_steps` where they are None."""
        start = self.start_step if self.start_step is not None else int(num_steps * EMA_START_FRACTION)
        left = max(num_steps - start, 1)
        decay = self.decay
        if decay is None:
            decay = min(EMA_MAX_DERIVED_DECAY, max(0.0, 1.0 - EMA_HORIZONS_AFTER_START / left))
        return self.model_copy(update={"decay": decay, "start_step": start})

    def horizon_error(self, num_steps: int) -> str | None:
        """Why this EMA cannot mean anything over a run of `num_steps` (None when it can)."""
        if not self.enabled:
            return None
        ema = self.resolve(num_steps)
        left = num_steps - ema.start_step
        if left <= 0:
            if ema.schedule == "constant":
                return None  # the EMA never decays: it is the final weights (a run stopped early, to be resumed)
            return (
                f"ema.start_step {ema.start_step} leaves no step of the {num_steps} (num_steps): with the "
                "cosine_delayed schedule the EMA would stay the initial weights"
            )
        horizon = 1.0 / (1.0 - ema.decay)
        if horizon > left:
            return (
                f"ema.decay {ema.decay} averages over ~{horizon:.0f} steps, more than the {left} steps left after "
                f"ema.start_step {ema.start_step} of num_steps {num_steps}: the EMA would be mostly the step-"
                f"{ema.start_step} weights. Lower ema.decay to <= {1 - 1 / left:.4g}, or leave decay and start_step "
                "unset (null) to derive them from num_steps"
            )
        return None


class ParallelConfig(Section):
    """How ranks share the model when the world size is above 1 (a single rank is never wrapped)."""

    strategy: Literal["ddp", "fsdp2"] = "ddp"
    """ddp: replicated weights, all-reduced gradients; fsdp2: fully_shard per joint layer and vision tower,
    then the root (sharded weights, gradients and optimizer state)."""
    mixed_precision: Literal["auto", "bfloat16", "float32"] = "auto"
    """fsdp2 parameter dtype in forward/backward (gradients reduce in float32).
    auto: bfloat16 on GPU, float32 on CPU."""
    reshard_after_forward: bool = True
    """fsdp2: free a layer's gathered weights after its forward (less memory, one more all-gather in backward)."""
    activation_checkpointing: bool = False
    """Recompute each joint layer's activations during backward instead of storing them."""
    fsdp_reduce_every_micro_batch: bool = True
    """fsdp2 with gradient accumulation: reduce-scatter every micro-batch, so each rank keeps only its shard of
    the gradients. false: accumulate unsharded float32 gradients over the step and reduce once (less traffic, but
    a float32 copy of every gradient on every rank: 12.5 GiB for lap-3b, 107 GiB for Gemma3-27B; docs/scaling.md)."""
    find_unused_parameters: bool | None = None
    """ddp: tolerate parameters without gradients. None: on for pi0 (its last VLM MLP and norm feed nothing)."""
    backend: Literal["auto", "gloo", "nccl"] = "auto"
    """Process-group backend when the loop starts one itself (torchrun); auto: nccl on GPU, gloo on CPU.
    Under Ray, TorchTrainer makes the same choice."""


class RayTrainConfig(Section):
    """Ray Train V2 (TorchTrainer): the worker group, run storage, retries and kept checkpoints."""

    num_workers: int = Field(1, ge=1)
    """Training workers (ranks); the global batch is split across them."""
    use_gpu: bool = False
    """One GPU per worker (nccl)."""
    cpus_per_worker: float = Field(0.5, gt=0)
    """CPUs reserved per worker. Keep it fractional on small machines: Ray Data and the driver need a budget
    (reserving every CPU makes Ray Data ingest hang)."""
    storage_path: str = "outputs/ray_results"
    """Run storage: checkpoints of run <name> land in <storage_path>/<name>/. A shared filesystem or s3:// for
    multi-node clusters; a relative path is made absolute from the working directory."""
    max_failures: int = Field(1, ge=-1)
    """Worker-group restarts from the last checkpoint before the run fails (0: none, -1: forever)."""
    num_to_keep: int = Field(2, ge=1)
    """Newest checkpoints kept in storage."""


class FaultInjectionConfig(Section):
    """A recovery drill: one worker exits abruptly once, and the run must resume from its last checkpoint."""

    at_step: int | None = Field(None, gt=0)
    """The worker exits with os._exit(1) right after this optimizer step. None: never."""
    rank: int = Field(0, ge=0)
    """Which rank exits."""
    marker: str | None = None
    """File created just before the exit; while it exists nothing is injected, so the retry runs through.
    None: <storage_path>/<run name>/fault_injected."""


class TrainConfig(Section):
    """One training run (shared by pretrain and finetune). CPU defaults are scaled down; docs/training.md
    lists the paper's values (the full profile)."""

    executor: Literal["ray", "local"] = "ray"
    """ray: a Ray Train TorchTrainer (the cluster at $RAY_ADDRESS, else a local instance); local: the loop in
    this process at world size 1 (no Ray)."""
    shards_dir: str = "outputs/shards"
    """What the shards stage wrote: train/val/eval splits, tokenizers and normalization stats."""
    tokenizer_dir: str | None = None
    """Text tokenizer directory (a published tokenizer for published weights). None: <shards_dir>/tokenizers/text."""
    match_tokenizer_vocab: bool = True
    """Set model.vocab_size to the tokenizer's (CPU presets learn their embedding); false: a mismatch is an error."""
    vlm_weights: str | None = None
    """Hugging Face checkpoint directory (safetensors + config.json) the VLM starts from, e.g. a downloaded
    google/paligemma-3b-pt-224 for lap-3b; every key is checked. None: random initialization (CPU presets)."""
    num_steps: int = Field(200, gt=0)
    """Optimizer steps (reference: 40,000)."""
    global_batch_size: int | None = Field(16, gt=0)
    """Samples per optimizer step over all ranks (reference: 2048); reached by gradient accumulation over
    micro-batches. None: micro_batch_size x world size."""
    micro_batch_size: int | None = Field(8, gt=0)
    """Samples per forward/backward on one rank. None: loader.batch_size."""
    seed: int = 0
    """Seed of the initial weights and of each step's flow noise and times."""
    log_every: int = Field(10, gt=0)
    """Steps between logged training metrics."""
    val_every: int | None = Field(100, gt=0)
    """Steps between validations (and one at the end). None: no validation."""
    val_batches: int = Field(4, gt=0)
    """Batches per validation split and rank."""
    val_splits: tuple[str, ...] | None = None
    """Shard splits validated on. None: val and every held-out embodiment (eval/<embodiment>)."""
    val_sample_steps: int = Field(10, gt=0)
    """Euler steps when sampling chunks for the action prediction error (reference: 10)."""
    checkpoint_every: int = Field(100, gt=0)
    """Steps between checkpoints (one is always written at the end; reference: 1000)."""
    num_threads: int | None = Field(None, gt=0)
    """torch intra-op threads per worker. None: the CPUs Ray reserves for it (at least 1), all cores locally."""
    log_checkpoint: bool = True
    """Log the final checkpoint (weights, config, stats, tokenizers; not the optimizer state) to MLflow."""
    optim: OptimConfig = OptimConfig(lr=1e-3, warmup_steps=20)
    """Optimizer and learning-rate schedule (CPU default: lr 1e-3, 20 warmup steps)."""
    ema: EmaConfig = EmaConfig()
    """Weight EMA (default: start_step and decay derived from num_steps)."""
    parallel: ParallelConfig = ParallelConfig()
    """DDP or FSDP2, mixed precision, activation checkpointing."""
    ray: RayTrainConfig = RayTrainConfig()
    """Worker group, storage, retries, kept checkpoints."""
    fault: FaultInjectionConfig = FaultInjectionConfig()
    """Recovery drill (off by default)."""

    @model_validator(mode="after")
    def _batches_divide(self) -> TrainConfig:
        if self.global_batch_size and self.micro_batch_size and self.global_batch_size % self.micro_batch_size:
            raise FieldError(
                "micro_batch_size",
                f"micro_batch_size ({self.micro_batch_size}) must divide global_batch_size ({self.global_batch_size})",
            )
        ranks = self.ray.num_workers if self.executor == "ray" else 1
        per_step = (self.micro_batch_size or 0) * ranks
        if self.global_batch_size and per_step and self.global_batch_size % per_step:
            raise FieldError(
                "global_batch_size",
                f"global_batch_size ({self.global_batch_size}) must be a multiple of micro_batch_size "
                f"({self.micro_batch_size}) x ray.num_workers ({ranks}): each step takes a whole number of "
                "micro-batches per rank",
            )
        return self

    @property
    def resolved_ema(self) -> EmaConfig:
        """The EMA this run keeps (decay and start_step set)."""
        return self.ema.resolve(self.num_steps)


def _ema_fits_the_run(cfg: TrainConfig) -> TrainConfig:
    """The params check of pretrain and finetune (a checkpoint's saved config is not re-judged on load)."""
    error = cfg.ema.horizon_error(cfg.num_steps)
    if error is not None:
        raise FieldError("ema", error)
    return cfg


REFERENCE_VLA0_MAX_TOKEN_LEN = 390
"""The reference's vla0_replicated max_token_len (its 10 x 7 integers and prompt); language_action.convention
reference requires it (Params._reference_vla0). Vla0Digits.REFERENCE_MAX_TOKEN_LEN is the same number (a test
holds them equal)."""


def _pretrain_overrides() -> dict[str, dict[str, Any]]:
    # lambda 0.6 for the replicated baselines (the paper's appendix); LAP keeps model.language_loss_weight (0.8)
    return registry.pretrain_overrides()


def _reference_overrides() -> dict[str, dict[str, Any]]:
    """Per method, the model keys language_action.convention reference requires (vla0_replicated's chunk)."""
    return registry.reference_overrides()


class PretrainConfig(TrainConfig):
    """The pretrain stage (a DVC matrix over methods) and the model-size study (pretrain_scaling). CPU defaults,
    sized for ~5 minutes per method on 2 cores (docs/experiments.md measures the levers)."""

    num_steps: int = Field(1500, gt=0)
    """Optimizer steps (paper: 40,000)."""
    global_batch_size: int | None = Field(32, gt=0)
    """Samples per optimizer step over all ranks (paper: 2048); gradient accumulation fills the gap to micro-batch
    x workers. None: micro_batch_size x world size."""
    micro_batch_size: int | None = Field(16, gt=0)
    """Samples per forward/backward on one rank: 2 ranks x 16 = the global batch. None: loader.batch_size."""
    log_every: int = Field(50, gt=0)
    """Steps between logged training metrics."""
    val_every: int | None = Field(500, gt=0)
    """Steps between validations on the val split and every held-out embodiment (and one at the end). None: no
    validation."""
    checkpoint_every: int = Field(500, gt=0)
    """Steps between checkpoints (one is always written at the end; paper: 1000)."""
    num_threads: int | None = Field(1, gt=0)
    """torch intra-op threads per worker: two 1-thread DDP ranks use both cores. None: the CPUs Ray reserves for
    it (at least 1), all cores locally."""
    optim: OptimConfig = OptimConfig(lr=3e-3, warmup_steps=100, schedule="cosine")
    """Optimizer and learning-rate schedule. CPU default: lr 3e-3 (tiny models from scratch reach 1e-3's loss in
    half the steps), 100 warmup steps, cosine to end_lr over the run; the paper: 1e-4, 5000, constant."""
    ray: RayTrainConfig = RayTrainConfig(num_workers=2, cpus_per_worker=1)
    """Worker group: 2 DDP ranks (more samples/s than one 2-thread rank: docs/experiments.md, "Throughput"), 1 CPU
    reserved each (the threads are num_threads; the driver keeps a budget); storage, retries, kept checkpoints."""

    methods: tuple[ModelVariant, ...] = registry.COMPARED
    """Methods the pretrain stage trains (its DVC matrix): LAP and the three replicated baselines."""
    model_overrides: dict[str, dict[str, Any]] = Field(default_factory=_pretrain_overrides)
    """Per method, model keys that differ from the model section (pi05_fast and vla0: lambda 0.6 as the paper's
    replicated baselines; vla0: 4-step chunks (the actions closed loop executes per query), 256 text tokens: the
    reference's 10 steps make a longer sequence and slower steps)."""
    scaling_method: ModelVariant = registry.DEFAULT
    """Method of the model-size study (the pretrain_scaling stage)."""
    scaling_presets: tuple[str, ...] = ()
    """Presets of the model-size study (its DVC matrix); the scaling-cpu profile sets scale-s, scale-m, scale-l."""
    scaling_num_steps: int | None = Field(1000, gt=0)
    """Optimizer steps of every model-size run (the same data budget for each size). None: num_steps."""
    out_dir: str = "outputs/pretrain"
    """One <method>-<preset>.json per run: MLflow run id, checkpoint path, final metrics."""

    _ema_check = model_validator(mode="after")(_ema_fits_the_run)


SEED_RUN = re.compile(r"(?P<method>[a-z0-9_]+?)(?:-seed(?P<offset>\d+))?")


def parse_seed_run(name: str, *, field: str = "method") -> tuple[str, int]:
    """(method, seed offset) of a training run's name: "lap" is (lap, 0), "lap-seed2" is (lap, 2)."""
    match = SEED_RUN.fullmatch(name)
    if match is None:
        raise FieldError(field, f"{name!r} is not a method name or <method>-seed<N>")
    return match["method"], int(match["offset"] or 0)


def seed_run_name(method: str, offset: int) -> str:
    """The inverse of parse_seed_run."""
    return method if offset == 0 else f"{method}-seed{offset}"


class PretrainSeedsConfig(Section):
    """More training seeds (the pretrain_seeds stage, a DVC matrix over `runs`). A section of its own, so that
    adding a seed reruns neither the pretrain stages nor anything they feed but the evaluation."""

    runs: tuple[str, ...] = ()
    """`<method>-seed<N>` trains `method` (one of pretrain.methods) as its pretrain stage does with pretrain.seed +
    N and loader.seed + N (initial weights, flow noise and times, data order, augmentation); N >= 1, seed 0 is the
    pretrain stage's own run (DVC's matrix is a cartesian product, so each run is named). The seeds profile: lap
    and pi05_fast with seeds 1 and 2."""

    @model_validator(mode="after")
    def _named_runs(self) -> PretrainSeedsConfig:
        for name in self.runs:
            if parse_seed_run(name, field="runs")[1] == 0:
                raise FieldError(
                    "runs", f"{name!r}: expected <method>-seed<N> with N >= 1 (seed 0 is the pretrain run)"
                )
        if len(set(self.runs)) != len(self.runs):
            raise FieldError("runs", f"expected distinct runs, got {list(self.runs)}")
        return self


class LoraConfig(Section):
    """LoRA fine-tuning (peft): low-rank adapters on the named nn.Linear layers, the base weights frozen."""

    rank: int = Field(16, ge=1)
    """r: the adapters' inner dimension (rank * (in + out) parameters per targeted Linear)."""
    alpha: float = Field(16.0, gt=0)
    """The adapters' update is scaled by alpha / rank."""
    target_modules: tuple[str, ...] = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
    """Names of the nn.Linear layers that get adapters (the last part of the module name: the attention and MLP
    projections of the VLM, the action expert and the vision tower); the model's names are checked when the
    fine-tune starts (lap.train.lora.check_targets)."""
    dropout: float = Field(0.0, ge=0, lt=1)
    """Dropout on the adapters' input during training."""
    base_dtype: Literal["float32", "bfloat16"] = "float32"
    """Storage dtype of the frozen base's matrices (every frozen parameter of 2 or more dims: Linear and embedding
    weights, conv kernels); its 1-D parameters (norm scales, biases) and the adapters with their optimizer state
    stay float32. bfloat16 halves the base and runs the forward under bfloat16 autocast (on CPUs without AMX at
    about 0.27x the float32 speed, hence the default); `lap plan --frozen-dtype` plans the same. A merge writes
    float32 weights either way (lap.train.lora.merged_weights)."""

    @field_validator("target_modules")
    @classmethod
    def _some_targets(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        if not value:
            raise ValueError("target_modules must name at least one nn.Linear layer (e.g. q_proj)")
        return value


class FinetuneConfig(TrainConfig):
    """The finetune stage: a pre-trained checkpoint on a held-out embodiment with N demonstrations."""

    num_steps: int = Field(60, gt=0)
    """Optimizer steps."""
    val_every: int | None = Field(30, gt=0)
    """Steps between validations (and one at the end). None: no validation."""
    checkpoint_every: int = Field(30, gt=0)
    """Steps between checkpoints (one is always written at the end)."""
    optim: OptimConfig = OptimConfig(lr=5e-4, warmup_steps=10)
    """Optimizer and learning-rate schedule (reference, LIBERO: lr 5e-5, 1000 warmup steps)."""
    ray: RayTrainConfig = RayTrainConfig(num_workers=2)
    """Worker group, storage, retries, kept checkpoints."""

    methods: tuple[ModelVariant, ...] = (registry.DEFAULT,)
    """Pre-trained methods fine-tuned (the finetune stage's DVC matrix)."""
    pretrained_dir: str = "outputs/pretrain"
    """Where the pretrain stage's manifests are (<method>-<preset>.json, naming the checkpoint)."""
    target_embodiment: str | None = None
    """Held-out embodiment fine-tuned on (its eval/<embodiment> shards). None: the first one in the shards. With
    `mixture`: only this embodiment's episodes of the mixture (None: all of them)."""
    mixture: str | None = None
    """Fine-tune on your own data: a mixture of data.mixtures whose stats and shards this stage builds (under
    data_dir/<mixture>/, normalized with its own statistics; docs/your-data.md). None: the held-out embodiment's
    eval split of the pre-training shards (shards_dir)."""
    num_episodes: tuple[int, ...] = (4,)
    """Demonstrations (episodes) fine-tuned on; several values give a data-efficiency curve (DVC matrix)."""
    episode_seed: int = 0
    """Seed of the choice of those episodes; the other episodes of the embodiment are its validation split."""
    language_loss_weight: float = Field(0.4, ge=0)
    """lambda of the fine-tuning loss (paper: 0.4)."""
    data_dir: str = "outputs/finetune/data"
    """Fine-tuning shards per (embodiment, episodes): <data_dir>/<embodiment>-<n>/ (written by the stage)."""
    out_dir: str = "outputs/finetune"
    """One <method>-<embodiment>-<n>.json per run."""
    lora: LoraConfig | None = None
    """LoRA fine-tuning: train only low-rank adapters (docs/training.md, "LoRA"). None: full fine-tune."""

    _ema_check = model_validator(mode="after")(_ema_fits_the_run)


class SweepGridConfig(Section):
    """One grid: the cartesian product of its axes, each value a params override of the pretrain run."""

    method: ModelVariant = registry.DEFAULT
    """Method every trial trains."""
    preset: str | None = None
    """Model preset of every trial. None: the model section's."""
    axes: dict[str, tuple[Any, ...]]
    """Dotted params key -> values (e.g. pretrain.optim.lr: [1e-4, 5e-5]); a value may also be a mapping of
    several keys set together (e.g. {model.action_horizon: 32, pretrain.shards_dir: outputs/shards-h32})."""

    @field_validator("axes")
    @classmethod
    def _non_empty(cls, axes: dict[str, tuple[Any, ...]]) -> dict[str, tuple[Any, ...]]:
        if not axes or any(not values for values in axes.values()):
            raise ValueError("every grid needs at least one axis, and every axis at least one value")
        return axes


def _sweep_grids() -> dict[str, SweepGridConfig]:
    lr, batch = "pretrain.optim.lr", "pretrain.global_batch_size"
    weight, horizon = "model.language_loss_weight", "model.action_horizon"
    fast = pi05_fast.METHOD.name
    return {
        "baseline": SweepGridConfig(axes={lr: (1e-3, 5e-4), batch: (8, 16)}),
        fast: SweepGridConfig(method=fast, axes={weight: (0.1, 0.4, 0.6, 0.8), horizon: (16,)}),
        "size": SweepGridConfig(axes={"model.preset": ("scale-s", "scale-m", "scale-l")}),
        "paper-baseline": SweepGridConfig(axes={lr: (1e-4, 5e-5), batch: (1024, 2048)}),
        f"paper-{fast}": SweepGridConfig(method=fast, axes={weight: (0.1, 0.4, 0.6, 0.8), horizon: (16, 32)}),
    }


class SweepConfig(Section):
    """pipelines.sweep: grids of pre-training runs, one MLflow parent run with a child per trial."""

    grid: str = "baseline"
    """Which entry of `grids` `pipelines.sweep` runs."""
    grids: dict[str, SweepGridConfig] = Field(default_factory=_sweep_grids)
    """Named grids: scaled-down CPU ones (baseline, pi05_fast, size) and the paper's (paper-*: lr {1e-4, 5e-5} x
    batch {1024, 2048}; FAST weight {0.1, 0.4, 0.6, 0.8} x horizon {16, 32}, which needs shards per horizon)."""
    executor: Literal["tune", "local"] = "tune"
    """tune: Ray Tune, one function trial per grid point, each running a TorchTrainer; local: the trials one after
    another in this process, each at world size 1."""
    num_steps: int | None = Field(60, gt=0)
    """Optimizer steps per trial. None: pretrain.num_steps."""
    metric: str = "val/flow_loss"
    """Final metric that ranks the trials (lower is better); the parent run records the best."""
    max_concurrent_trials: int = Field(1, ge=1)
    """Trials at once; each needs cpus_per_trial plus its workers' CPUs."""
    cpus_per_trial: float = Field(0.25, gt=0)
    """CPUs of the Tune trial process itself (the TorchTrainer driver); it must be above 0."""
    out_dir: str = "outputs/sweep"
    """<grid>.json: parent run id, one entry per trial (overrides, run id, metrics)."""

    @model_validator(mode="after")
    def _known_grid(self) -> SweepConfig:
        if self.grid not in self.grids:
            raise FieldError("grid", f"grid {self.grid!r} is not one of the grids: {sorted(self.grids)}")
        return self


# --------------------------------------------------------------------------------------------------
# evaluate / report: offline metrics, closed-loop success with intervals, analyses, the comparison report
# --------------------------------------------------------------------------------------------------


class OfflineEvalConfig(Section):
    """Offline metrics of a checkpoint on the val split (seen) and every eval/<embodiment> split (unseen)."""

    max_samples_per_split: int | None = Field(64, gt=0)
    """Robot rows read from the start of each evaluation split (the splits are shuffled). None: every row."""
    batch_size: int = Field(32, gt=0)
    """Samples per forward."""
    flow_steps: int = Field(10, gt=0)
    """Euler steps when sampling chunks for the action prediction error (reference: 10)."""
    decode_samples: int = Field(64, ge=0)
    """Rows per (split, dataset, embodiment) group decoded greedily for the decode accuracy (LAP variants); 64:
    every row read."""
    decode_max_tokens: int = Field(64, gt=0)
    """Longest decoded answer, in tokens."""
    tsne_samples: int = Field(32, ge=0)
    """Rows per group whose answer embeddings enter the t-SNE (variants with answer tokens)."""
    seed: int = 0
    """Seed of the flow noise and times, and of the bootstrap over episodes; the same for every method."""
    bootstrap_resamples: int = Field(1000, ge=100)
    """Resamples of the bootstrap over episodes behind the offline intervals (lap.eval.offline.offline_intervals)."""


class ClosedLoopEvalConfig(Section):
    """Zero-shot closed-loop success in the simulator, on seen and held-out embodiments."""

    enabled: bool = True
    """Run the closed-loop evaluation at all."""
    seen_embodiments: tuple[str, ...] = ("panda", "sawyer", "iiwa")
    """Training embodiments evaluated (lap/sim/embodiments.py)."""
    unseen_embodiments: tuple[str, ...] = HELD_OUT_ARMS
    """Held-out embodiments evaluated zero-shot (the study profile: every arm it holds out)."""
    tasks: tuple[str, ...] = ("lift",)
    """Tasks on every embodiment (lap/sim/tasks.py)."""
    trials: ClosedLoopConfig = ClosedLoopConfig(seed=100_000, num_videos=1)
    """Trials per (embodiment, task) (default 20, as the paper), their seeds (the same for every method; by
    default the first of EvaluateConfig.seed_ranges.test), actions per query (must equal sim.closed_loop's), time
    limit and videos (one mp4 per pair and method, logged to MLflow)."""
    seen_trials: int | None = Field(None, gt=0)
    """Trials per seen (embodiment, task); None: trials.num_trials (held-out pairs always get that)."""
    executor: Literal["ray", "local"] = "ray"
    """ray: trial blocks as Ray tasks, one core each (the cluster at $RAY_ADDRESS, else a local instance);
    local: one after another in this process."""
    num_cpus: int | None = Field(None, ge=1)
    """CPUs of the local Ray instance (parallel trial streams); None: every core."""
    trials_per_task: int = Field(10, gt=0)
    """Trials per Ray task (a block of consecutive seeds of one embodiment and task)."""
    image_size: int = Field(64, ge=8)
    """Rendered camera size; must equal sim.image_size (what the demonstrations were recorded at; EQUAL_KEYS)."""
    fps: int = Field(10, gt=0)
    """Control rate; must equal sim.fps (EQUAL_KEYS)."""
    embodiment_fps: dict[str, int] = {}
    """Embodiment -> its own control rate (Hz, dividing the 500 Hz physics), e.g. {ur5e: 20}; must equal the rate
    sim.recording records it at (Params checks). An embodiment not listed runs at fps (the default: none listed)."""
    flow_steps: int = Field(10, gt=0)
    """Euler steps per predicted chunk."""
    rtc_beta: float = Field(5.0, ge=0)
    """Real-time chunking's guidance clip beta for the asynchronous rtc trials (lap/sim/async_run.py,
    benchmarks/rtc.py), passed to the server as serve.rtc_beta; 5, the paper's (lap.model.guidance.DEFAULT_BETA)."""
    frame: Literal["base", "end_effector"] = "base"
    """Frame named in the prompt (the reference's DROID client names none, so base)."""
    jpeg_quality: int = Field(95, ge=1, le=100)
    """Camera images are JPEG-coded as the shards stored them; must equal shards.jpeg_quality (EQUAL_KEYS)."""
    safety: SafetyConfig = SafetyConfig()
    """Per-step and workspace limits applied to every chunk, as the policy server applies them."""

    @model_validator(mode="after")
    def _known_names(self) -> ClosedLoopEvalConfig:
        check_arms_and_tasks(self, ("seen_embodiments", "unseen_embodiments"), what="seen and unseen")
        evaluated = (*self.seen_embodiments, *self.unseen_embodiments)
        for name, fps in self.embodiment_fps.items():
            if name not in evaluated:
                raise FieldError(f"embodiment_fps.{name}", f"{name!r} is not evaluated; expected one of {evaluated}")
            check_fps(fps, f"embodiment_fps.{name}")
        return self

    def fps_of(self, embodiment: str) -> int:
        """The control rate `embodiment`'s trials run at: its embodiment_fps, else fps."""
        return self.embodiment_fps.get(embodiment, self.fps)


SeedRole = Literal["tuning", "test"]


class SeedRangesConfig(Section):
    """The closed-loop trial seeds by role, never mixed (docs/evaluation.md, "Three seed ranges"). The third
    range, the demonstrations', is the set of seeds the simulator recorded (data/sim/*/meta/lap.json
    episode_seeds, hashed below 2**31): the evaluate stage checks every trial seed against it at run time."""

    tuning: tuple[int, int] = (1000, 99_999)
    """Inclusive [first, last]: the trials every recipe and lever was chosen on (docs/experiments.md: 1000+ and
    5000-5019; `lap sim` closed loops start at sim.closed_loop.seed 1000). Never reported as a result."""
    test: tuple[int, int] = (100_000, 199_999)
    """Inclusive [first, last]: the trials reported as results; nothing is chosen on them."""

    @model_validator(mode="after")
    def _disjoint(self) -> SeedRangesConfig:
        for role in ("tuning", "test"):
            first, last = getattr(self, role)
            if not 0 <= first <= last:
                raise FieldError(role, f"expected [first, last] with 0 <= first <= last, got [{first}, {last}]")
        if self.tuning[0] <= self.test[1] and self.test[0] <= self.tuning[1]:
            raise FieldError(
                "test", f"{list(self.test)} overlaps tuning {list(self.tuning)}: the ranges must be disjoint"
            )
        return self

    def role_of(self, first: int, last: int) -> SeedRole | None:
        """The role whose range holds every seed of [first, last], or None."""
        for role in ("tuning", "test"):
            lo, hi = getattr(self, role)
            if lo <= first and last <= hi:
                return role  # type: ignore[return-value]
        return None


class TsneConfig(Section):
    perplexity: float = Field(30.0, gt=0)
    """t-SNE perplexity (capped below the number of points)."""
    max_iter: int = Field(1000, ge=250)
    """Optimization iterations."""
    seed: int = 0
    """Seed of the embedding's initialization."""
    neighbours: int = Field(10, gt=0)
    """k of the overlap score: the share of an unseen point's k nearest neighbours (embedding space) that are seen."""


class EvaluateConfig(Section):
    shards_dir: str = "outputs/shards"
    """Evaluation shards: val (seen embodiments) and eval/<embodiment> (held out), stats and tokenizers."""
    pretrain_dir: str = "outputs/pretrain"
    """The pretrain stages' manifests (<method>-<preset>.json: MLflow run id, checkpoint)."""
    finetune_dir: str | None = "outputs/finetune"
    """The finetune stage's manifests (<method>-<embodiment>-<n>.json). None: no fine-tuning analyses."""
    methods: tuple[ModelVariant, ...] = registry.COMPARED
    """Methods compared; each needs a pretrain manifest at `preset` (a missing one is an error)."""
    preset: str = "tiny"
    """Model preset of the compared checkpoints."""
    scaling_presets: tuple[str, ...] = ()
    """The size family: every method with pretrain manifests at two or more of these presets gets scaling curves
    (the scaling-cpu profile sets scale-s, scale-m, scale-l)."""
    out_dir: str = "outputs/evaluate"
    """metrics.json (dvc metrics), plots/*.csv (dvc plots), results.json, videos/, manifest.json."""
    use_ema: bool = True
    """Evaluate the EMA weights (the raw weights when false or when a checkpoint has none)."""
    confidence: float = Field(0.95, gt=0, lt=1)
    """Level of every success interval (Clopper-Pearson and the UMAU interval of Vincent et al. 2024)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where the checkpoints run; auto: cuda when available."""
    num_threads: int | None = Field(1, gt=0)
    """torch intra-op threads: tiny matmuls only contend with more on a 2-core machine (docs/experiments.md,
    "Threads per process").
    None: torch's default (every core)."""
    offline: OfflineEvalConfig = OfflineEvalConfig()
    """Losses, token accuracy, action error and decode accuracy per group, seen vs unseen."""
    closed_loop: ClosedLoopEvalConfig = Field(default_factory=ClosedLoopEvalConfig)
    """Closed-loop success with intervals on seen and unseen embodiments."""
    finetune_trials: int | None = Field(20, gt=0)
    """Trials per task of each fine-tuned checkpoint on its target embodiment (data and compute efficiency).
    None: closed_loop.trials.num_trials."""
    seed_runs: tuple[str, ...] = ()
    """More training seeds of the compared methods, evaluated in closed loop on the same trials
    (<method>-seed<N>, runs of pretrain_seeds.runs; the report's "Training seeds": each seed's success, mean and
    spread, and the pairs of methods compared over seeds and trials, lap.eval.seeds)."""
    seed_ranges: SeedRangesConfig = SeedRangesConfig()
    """Which trial seeds are tuning seeds and which are test seeds."""
    role: SeedRole = "test"
    """What this evaluation's closed-loop tables are: test (results: every trial seed in seed_ranges.test) or
    tuning (choosing a lever or a recipe: every trial seed in seed_ranges.tuning). Checked at load and run time."""
    blind_expert: bool = True
    """Also run the blind expert (the scripted expert planning for every object at the centre of its placement
    range) on the compared methods' trials: how much the tasks need vision (`blind_expert` in metrics.json)."""
    sim_dir: str | None = "data/sim"
    """The simulator's recorded datasets: the closed-loop trial seeds are checked against their episode seeds
    (a trial must not start where a demonstration started). None: not checked."""
    tsne: TsneConfig = TsneConfig()
    """The embodiment t-SNE of the answer embeddings."""
    progress: bool = True
    """Show progress bars."""

    @model_validator(mode="after")
    def _distinct_methods(self) -> EvaluateConfig:
        if not self.methods or len(set(self.methods)) != len(self.methods):
            raise FieldError("methods", f"expected distinct method names, got {list(self.methods)}")
        return self

    @model_validator(mode="before")
    @classmethod
    def _trial_seed_of_the_role(cls, raw: Any) -> Any:
        """closed_loop.trials.seed left out: the first seed of the role's range (test: 100000), not the sim's 1000."""
        if not isinstance(raw, dict):
            return raw
        cl = raw.get("closed_loop", {})
        trials = cl.get("trials", {}) if isinstance(cl, dict) else None
        if not isinstance(trials, dict) or "seed" in trials:
            return raw
        if "trials" not in cl:  # the field's default trials (ClosedLoopEvalConfig.trials), at the role's seed
            trials = ClosedLoopEvalConfig.model_fields["trials"].default.model_dump(exclude={"seed"})
        role, ranges = raw.get("role", "test"), raw.get("seed_ranges", {})
        found = ranges.get(role) if isinstance(ranges, dict) else getattr(ranges, str(role), None)
        first = (found or getattr(SeedRangesConfig(), str(role), (None,)))[0]
        if first is None:
            return raw  # an unknown role: its own error follows
        return {**raw, "closed_loop": {**cl, "trials": {**trials, "seed": first}}}

    @property
    def trial_seeds(self) -> tuple[int, int]:
        """Inclusive [first, last] of every closed-loop trial seed this evaluation runs (trial i: seed + i)."""
        cl = self.closed_loop
        most = max(cl.trials.num_trials, cl.seen_trials or 0, self.finetune_trials or 0)
        return cl.trials.seed, cl.trials.seed + most - 1

    @model_validator(mode="after")
    def _seeds_of_the_role(self) -> EvaluateConfig:
        if not self.closed_loop.enabled:
            return self
        first, last = self.trial_seeds
        if self.seed_ranges.role_of(first, last) != self.role:
            lo, hi = getattr(self.seed_ranges, self.role)
            raise FieldError(
                "closed_loop.trials.seed",
                f"trial seeds {first}-{last} are not all {self.role} seeds (role {self.role!r}: seed_ranges."
                f"{self.role} is {lo}-{hi}); "
                + (
                    "a result must not be read on seeds its recipe was tuned on"
                    if self.role == "test"
                    else "choose levers on tuning seeds only, never on the test range"
                ),
            )
        return self


class ReportConfig(Section):
    evaluate_dir: str = "outputs/evaluate"
    """Where the evaluate stage wrote its manifest.json (the MLflow run the report is built from)."""
    out_dir: str = "outputs/report"
    """report.md, report.html and the figures (PNG) beside them."""
    title: str = "LAP: evaluation report"
    """Page title."""
    ui_url: str | None = None
    """Base URL of the MLflow UI the run links point at. None: the tracking URI when it is http(s), else
    http://<tracking.server_host>:<tracking.server_port> (`lap mlflow` on the same store)."""


# --------------------------------------------------------------------------------------------------
# retrain: scheduled retraining on new data, with a champion/challenger promotion gate
# --------------------------------------------------------------------------------------------------

GATE_OFFLINE_METRICS = (
    "flow_loss",
    "ce_loss",
    "action_l2",
    "action_mse",
    "translation_error_m",
    "rotation_error_rad",
    "gripper_error",
    "decode_translation_error_m",
    "decode_rotation_error_rad",
)
"""Offline metrics the gate may compare: losses and errors, lower is better (lap/eval/offline.py)."""


class RetrainEvalConfig(Section):
    """The fixed evaluation that the challenger and the champion both run, in the same retrain."""

    shards_dir: str = "outputs/shards"
    """Offline evaluation shards (val and eval/<embodiment>); point it at a pinned copy to keep one set across
    retrains (the default is the shards the pipeline just rebuilt, the same for both models)."""
    use_ema: bool = True
    """Evaluate the EMA weights (the raw weights when a checkpoint has none)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where the checkpoints run; auto: cuda when available."""
    num_threads: int | None = Field(1, gt=0)
    """torch intra-op threads. None: torch's default."""
    offline: OfflineEvalConfig = OfflineEvalConfig(decode_samples=0, tsne_samples=0)
    """Offline metrics (lap.eval.offline), with the same noise seeds for both models (no decodes, no t-SNE)."""
    closed_loop: ClosedLoopEvalConfig | None = None
    """Closed-loop trials (lap.eval.closed_loop): the same embodiments, tasks and trial seeds for both models.
    None: the evaluate stage's closed_loop section (its embodiments, tasks, trial counts and the tasks' own time
    limits) on tuning seeds: promoting is a choice, and choices are made on evaluate.seed_ranges.tuning, never on
    the test seeds the evaluation reports."""
    progress: bool = True
    """Show progress bars over the offline batches."""

    def resolved(self, evaluate: EvaluateConfig) -> RetrainEvalConfig:
        """This config with closed_loop set (when None, the evaluate stage's from the first tuning seed)."""
        if self.closed_loop is not None:
            return self
        cl = evaluate.closed_loop
        trials = cl.trials.model_copy(update={"seed": evaluate.seed_ranges.tuning[0]})
        return self.model_copy(update={"closed_loop": cl.model_copy(update={"trials": trials})})


class ClosedLoopGateConfig(Section):
    """Closed-loop success of the challenger against the champion's on the same seeded trials."""

    population: Literal["all", "seen", "unseen"] = "all"
    """Which embodiments' trials are compared: all, the training (seen) ones or the held-out (unseen) ones."""
    min_success_rate: float = Field(0.0, ge=0, le=1)
    """Absolute: the challenger's success rate must reach this (also on the first run, with no champion)."""
    min_improvement: float = Field(0.05, ge=-1, le=1)
    """Challenger rate minus champion rate on the same trials must be at least this (negative: a tolerated drop)."""
    require_significance: bool = True
    """Also require the one-sided exact paired test (trial by trial, same seeds) to find the challenger better
    at gate.confidence."""


class OfflineGateConfig(Section):
    """Offline errors of the challenger against the champion's on the same evaluation rows."""

    metrics: tuple[str, ...] = ("seen/action_mse", "unseen/action_mse")
    """`<seen|unseen>/<metric>` for metrics where lower is better (GATE_OFFLINE_METRICS)."""
    max_regression: float = Field(0.05, ge=0)
    """Relative: challenger <= champion x (1 + max_regression) for every metric."""
    max_value: dict[str, float] = {}
    """Absolute ceilings per metric (also on the first run, with no champion)."""

    @field_validator("metrics")
    @classmethod
    def _known_metrics(cls, metrics: tuple[str, ...]) -> tuple[str, ...]:
        for key in metrics:
            which, _, name = key.partition("/")
            if which not in ("seen", "unseen") or name not in GATE_OFFLINE_METRICS:
                raise ValueError(
                    f"{key!r}: expected <seen|unseen>/<metric> with a metric where lower is better: "
                    f"{', '.join(GATE_OFFLINE_METRICS)}"
                )
        if len(set(metrics)) != len(metrics):
            raise ValueError(f"metrics must be distinct, got {list(metrics)}")
        return metrics

    @model_validator(mode="after")
    def _ceilings_are_gated(self) -> OfflineGateConfig:
        unknown = sorted(set(self.max_value) - set(self.metrics))
        if unknown:
            raise FieldError("max_value", f"names metrics not in metrics: {unknown}")
        return self


class GateConfig(Section):
    """When a challenger replaces the champion: every criterion must pass."""

    confidence: float = Field(0.95, gt=0, lt=1)
    """Level of the paired test and of the recorded success intervals."""
    closed_loop: ClosedLoopGateConfig = ClosedLoopGateConfig()
    """Closed-loop success criteria (skipped when evaluation.closed_loop.enabled is false)."""
    offline: OfflineGateConfig = OfflineGateConfig()
    """Offline error criteria."""


class RetrainConfig(Section):
    """`lap retrain`: detect new data, rerun the pipeline, gate the new model against the champion."""

    out_dir: str = "outputs/retrain"
    """state.json (the data the last retrain consumed), decision.json (the latest), decisions/<id>.json."""
    lock_file: str | None = None
    """Exclusive lock (flock) held for the whole run. None: <out_dir>/retrain.lock."""
    refresh_stage: str | None = "fetch"
    """Stage forced first on every run so the source manifest sees new files upstream. None: none."""
    source_manifest: str | None = "outputs/fetch/manifest.json"
    """The fetch manifest whose per-file sha256 form the source checksum. None: only DVC decides."""
    data_stages: tuple[str, ...] = ("fetch", "sim", "stats", "shards")
    """Stages whose `dvc status` and dvc.lock outputs count as the data."""
    targets: tuple[str, ...] = ("pretrain@lap",)
    """`dvc repro` targets that rebuild the model (with whatever upstream changed). Empty: the whole pipeline."""
    model_manifest: str = "outputs/pretrain/lap-tiny.json"
    """The training stage's manifest (MLflow run id, checkpoint) of the model the targets produce."""
    evaluation: RetrainEvalConfig = Field(default_factory=RetrainEvalConfig)
    """The fixed evaluation of challenger and champion."""
    gate: GateConfig = GateConfig()
    """Promotion criteria."""
    fail_on_rejection: bool = False
    """Exit non-zero (3) when the challenger is rejected; by default a rejection is a normal outcome (0)."""

    @model_validator(mode="after")
    def _population_is_evaluated(self) -> RetrainConfig:
        loop, population = self.evaluation.closed_loop, self.gate.closed_loop.population
        if loop is None:  # the evaluate stage's: checked when resolved (lap.retrain.runner)
            return self
        if not loop.enabled and not self.gate.offline.metrics:
            raise FieldError(
                "gate", "the gate has no criterion: enable evaluation.closed_loop or list gate.offline.metrics"
            )
        if loop.enabled and population != "all":
            names = loop.seen_embodiments if population == "seen" else loop.unseen_embodiments
            if not names:
                raise FieldError("gate.closed_loop.population", f"{population!r} but no {population} embodiment is run")
        return self


# --------------------------------------------------------------------------------------------------
# The whole file
# --------------------------------------------------------------------------------------------------


class ProfileConfig(Section):
    """A named set of overrides on top of params.yaml: `lap config check --profile NAME` validates it,
    `lap config profile NAME` prints it as `dvc exp run -S` arguments, `make run PROFILE=NAME` runs it."""

    description: str = ""
    set: dict[str, Any] = {}
    """Dotted key path -> value (scalars or lists of scalars, so each is one `-S key=value`)."""

    @field_validator("set")
    @classmethod
    def _scalar_values(cls, values: dict[str, Any]) -> dict[str, Any]:
        for key, value in values.items():
            items = value if isinstance(value, list) else [value]
            if not all(v is None or isinstance(v, str | int | float | bool) for v in items):
                raise ValueError(f"{key}: expected a scalar or a list of scalars, got {value!r}")
            if any(isinstance(v, str) and (not v or any(c.isspace() or c in "'\"$`" for c in v)) for v in items):
                raise ValueError(f"{key}: string values must be non-empty words (no spaces or quotes), got {value!r}")
        return values


def _default_model() -> ModelConfig:
    """The embedded default's model: the tiny preset without knowledge insulation (a VLM from random weights has
    nothing to insulate; the paper: "not required by LAP"), its tower on 8-px patches with the 8 x 8 grid pooled to
    4 x 4 tokens per view (finer patches localize the cube at the preset's sequence length; docs/experiments.md)."""
    return ModelConfig.model_validate(
        {"preset": "tiny", "knowledge_insulation": False, "vision": {"patch_size": 8, "pool": 2}}
    )


DEFAULT_OVERRIDES: dict[str, str] = {
    "language_action.prompt_state": "the reference's prompt carries state tokens, and so does every "
    "LanguageActionConfig() of library code; the embedded default drops them so that the policy must find the "
    "cube in the images rather than follow its own arm (docs/experiments.md)",
    "finetune.target_embodiment": "the default names the held-out arm it fine-tunes on (ur5e, the first of "
    "sim.held_out_embodiments); the model's None takes the first held-out embodiment of whatever shards are given",
    "retrain.gate.closed_loop.min_improvement": "the CPU demo's gate: a challenger as good as the champion is "
    "promoted (the tiny models' success is too low for a superiority test to pass); the model's 0.05 is for a real "
    "deployment with >= 20 trials per (embodiment, task) (docs/retraining.md)",
    "retrain.gate.closed_loop.require_significance": "the CPU demo's gate, as min_improvement; a real deployment "
    "keeps the model's paired test (docs/retraining.md)",
    "evaluate.closed_loop.seen_trials": "the CPU default's time budget: 10 trials per training arm (30 seen trials "
    "pooled over the three) keep `make run` near 45 minutes on two cores; the model's None gives each seen pair the "
    "held-out pairs' count (20, as the paper): `--set evaluate.closed_loop.seen_trials=null` where time allows",
    "profiles": "named override sets exist only in params.yaml (no stage reads them); the model has none",
}
"""Key path -> reason for each key where params.yaml (the embedded default) deliberately differs from the models'
default; every other key params.yaml holds equals the default (tests/unit/test_config_defaults.py,
`default_disagreements`). A path also covers the keys below it."""

_CLOSED_LOOP_EQUAL: tuple[tuple[str, str, str], ...] = (
    ("jpeg_quality", "shards.jpeg_quality", "the policy sees the JPEG artifacts it trained on"),
    ("image_size", "sim.image_size", "trials render at the demonstrations' camera size"),
    ("fps", "sim.fps", "trials run at the demonstrations' control rate"),
    (
        "trials.actions_per_query",
        "sim.closed_loop.actions_per_query",
        "the evaluation executes chunks as the `lap sim eval` runs its recipe was chosen on did",
    ),
)
"""(key below a closed_loop section, other key, why): what the evaluate stage's and the retraining job's closed
loops must both keep equal to the recording."""

EQUAL_KEYS: tuple[tuple[str, str, str], ...] = (
    ("serve.jpeg_quality", "shards.jpeg_quality", "the served model sees the JPEG artifacts it was trained on"),
    *((f"evaluate.closed_loop.{key}", other, why) for key, other, why in _CLOSED_LOOP_EQUAL),
    *((f"retrain.evaluation.closed_loop.{key}", other, why) for key, other, why in _CLOSED_LOOP_EQUAL),
)
"""(key, other key, why): values that must be equal, checked by Params (a key under a section that is None, such
as retrain.evaluation.closed_loop left to the evaluate stage's, is not checked)."""

_MISSING = object()


def _lookup_path(node: Any, path: str) -> Any:
    for part in path.split("."):
        node = node.get(part, _MISSING) if isinstance(node, dict) else getattr(node, part, _MISSING)
        if node is _MISSING or node is None:
            return _MISSING
    return node


# -- vlm_pretrain: the tiny VLM pre-trained on the simulator's vision-language corpus (docs/training.md) -----


class VlmPretrainConfig(Section):
    """The vlm_pretrain stage (a DVC matrix over `runs`, none by default): the VLM alone, trained with
    cross-entropy on the answers of lap.sim.vl_corpus, its checkpoint loadable through pretrain.vlm_weights."""

    runs: tuple[str, ...] = ()
    """`seed<N>`: one run with corpus and training seed N, written to <out_dir>/seed<N>. The vlm profile: seed0."""
    out_dir: str = "outputs/vlm_pretrain"
    """Each run's folder: vlm/ (the checkpoint pretrain.vlm_weights loads), metrics.json, held_out.jsonl."""
    pretrain_dep: str = "lap/model"
    """A path the pretrain stages depend on (dvc.yaml), so DVC orders them: the vlm profile sets the run's
    folder; the default names a path pretrain already depends on, which adds nothing to its run."""
    shards_dir: str = "outputs/shards"
    """Its tokenizer (<shards_dir>/tokenizers/text) is the one the methods train with: the embedding must match."""
    num_train_scenes: int = Field(1500, gt=0, le=4096)
    """Training scenes (8 questions each)."""
    num_held_out_scenes: int = Field(200, gt=0)
    """Held-out scenes (none repeats a training layout): the accuracy's questions."""
    max_objects: int = Field(4, ge=1, le=6)
    """Cubes per scene: 1 to this many, of distinct colours."""
    num_steps: int = Field(1200, gt=0)
    """Optimizer steps."""
    batch_size: int = Field(32, gt=0)
    lr: float = Field(3e-3, gt=0)
    """AdamW peak learning rate (linear warmup, cosine to 0)."""
    warmup_steps: int = Field(50, ge=0)
    weight_decay: float = Field(1e-4, ge=0)
    eval_batch_size: int = Field(100, gt=0)
    max_answer_tokens: int = Field(24, gt=0)
    """Greedy decoding stops here (the longest answer, a position in numbers, is ~16 digit-split tokens)."""
    num_threads: int = Field(2, gt=0)
    """torch intra-op threads."""
    log_every: int = Field(50, gt=0)

    @model_validator(mode="after")
    def _seed_runs(self) -> VlmPretrainConfig:
        for name in self.runs:
            if not re.fullmatch(r"seed\d+", name):
                raise FieldError("runs", f"{name!r}: expected seed<N>")
        if len(set(self.runs)) != len(self.runs):
            raise FieldError("runs", f"duplicate runs in {list(self.runs)}")
        return self

    @staticmethod
    def run_seed(name: str) -> int:
        if not re.fullmatch(r"seed\d+", name):
            raise ValueError(f"vlm_pretrain run {name!r}: expected seed<N>")
        return int(name[4:])


class Params(Section):
    """params.yaml. Each field is one stage's section, in params.yaml's order."""

    language_action: LanguageActionConfig = LanguageActionConfig()
    """The language-action text format, windows, idle filter, prompt and convention (shards and checkpoints)."""
    tracking: TrackingConfig = TrackingConfig()
    """MLflow: tracking store, experiment names, model registry, the local server."""
    ray: RayConfig = RayConfig()
    """The local Ray head (`lap ray start`) and the Jobs API address."""
    model: ModelConfig = Field(default_factory=_default_model)
    """The model: a preset (`lap model info PRESET`) and the keys that differ from it."""
    fetch: FetchConfig = FetchConfig()
    """Mirroring dataset sources into data/raw."""
    data: DataConfig = DataConfig()
    """What the stats and shards stages read (mixtures of sources) and how episodes are split."""
    stats: StatsConfig = StatsConfig()
    """Normalization statistics."""
    shards: ShardsConfig = ShardsConfig()
    """The shuffled language-action shards and their tokenizers."""
    loader: LoaderConfig = LoaderConfig()
    """The streaming loader: batches, order, augmentation."""
    serve: ServeConfig = ServeConfig()
    """The websocket policy server."""
    sim: SimConfig = Field(default_factory=SimConfig)
    """The simulator's demonstrations (the embedded default's data) and `lap sim eval`'s closed loops."""
    evaluate: EvaluateConfig = Field(default_factory=EvaluateConfig)
    """Offline metrics and closed-loop success of the compared methods."""
    report: ReportConfig = ReportConfig()
    """The comparison report built from the evaluate stage's MLflow run."""
    pretrain: PretrainConfig = PretrainConfig()
    """Pre-training of every method (and the model-size study)."""
    pretrain_seeds: PretrainSeedsConfig = PretrainSeedsConfig()
    """More training seeds of the pretrain stage's methods."""
    vlm_pretrain: VlmPretrainConfig = VlmPretrainConfig()
    """The VLM pre-trained on the simulator's vision-language corpus (off by default; the vlm profile)."""
    finetune: FinetuneConfig = FinetuneConfig()
    """Fine-tuning pre-trained checkpoints on a held-out embodiment."""
    sweep: SweepConfig = SweepConfig()
    """Grids of pre-training runs (`pipelines.sweep`)."""
    retrain: RetrainConfig = Field(default_factory=RetrainConfig)
    """Scheduled retraining with a champion/challenger gate (`lap retrain`, docs/retraining.md)."""
    profiles: dict[str, ProfileConfig] = {}
    """Named override sets (default, study, full-oxe, ...); no stage reads this section."""

    @model_validator(mode="after")
    def _equal_keys(self) -> Params:
        for key, other, why in EQUAL_KEYS:
            mine, theirs = _lookup_path(self, key), _lookup_path(self, other)
            if mine is not _MISSING and theirs is not _MISSING and mine != theirs:
                # field "": the message itself starts with the key path and names both keys
                raise FieldError("", f"{key} ({mine!r}) must equal {other} ({theirs!r}): {why}")
        return self

    @model_validator(mode="after")
    def _closed_loop_rates(self) -> Params:
        """Every evaluated embodiment runs at the rate its demonstrations were recorded at (sim.recording)."""
        sections = {"evaluate.closed_loop": self.evaluate.closed_loop, "retrain.evaluation.closed_loop": None}
        sections["retrain.evaluation.closed_loop"] = _lookup_path(self, "retrain.evaluation.closed_loop")
        for key, loop in sections.items():
            if loop is _MISSING or loop is None:
                continue
            for name in (*loop.seen_embodiments, *loop.unseen_embodiments):
                if loop.fps_of(name) != self.sim.fps_of(name):
                    raise FieldError(
                        "",
                        f"{key}.embodiment_fps.{name} ({loop.fps_of(name)}) must equal the rate sim records it at "
                        f"({self.sim.fps_of(name)}: sim.recording.{name}.fps, else sim.fps): trials run at the "
                        "demonstrations' control rate",
                    )
        return self

    @model_validator(mode="after")
    def _finetune_mixture_exists(self) -> Params:
        if self.finetune.mixture is not None and self.finetune.mixture not in self.data.mixtures:
            known = ", ".join(sorted(self.data.mixtures)) or "none"
            raise FieldError(
                "finetune.mixture", f"{self.finetune.mixture!r} is not one of data.mixtures (known: {known})"
            )
        return self

    @model_validator(mode="after")
    def _evaluated_seeds_are_trained(self) -> Params:
        for name in self.pretrain_seeds.runs:
            if parse_seed_run(name)[0] not in self.pretrain.methods:
                known = list(self.pretrain.methods)
                raise FieldError("pretrain_seeds.runs", f"{name!r}: its method is not one of pretrain.methods {known}")
        for name in self.evaluate.seed_runs:
            method, _ = parse_seed_run(name, field="evaluate.seed_runs")
            if name not in self.pretrain_seeds.runs or method not in self.evaluate.methods:
                trained, compared = list(self.pretrain_seeds.runs), list(self.evaluate.methods)
                raise FieldError(
                    "evaluate.seed_runs",
                    f"{name!r} must be a run of pretrain_seeds.runs {trained} of one of evaluate.methods {compared}",
                )
        return self

    @model_validator(mode="before")
    @classmethod
    def _reference_vla0_default(cls, raw: Any) -> Any:
        """Without pretrain.model_overrides, the reference convention's VLA-0 is the reference's (10 steps, 390)."""
        lang = raw.get("language_action") if isinstance(raw, dict) else None  # a dict, or a section object
        if (lang.get("convention") if isinstance(lang, dict) else getattr(lang, "convention", None)) != "reference":
            return raw
        pretrain = raw.get("pretrain") or {}
        if not isinstance(pretrain, dict) or "model_overrides" in pretrain:
            return raw
        overrides = {**_pretrain_overrides(), **_reference_overrides()}
        return {**raw, "pretrain": {**pretrain, "model_overrides": overrides}}

    @model_validator(mode="after")
    def _reference_vla0(self) -> Params:
        """language_action.convention reference trains VLA-0 as the reference does: 10-step chunks, 390 tokens."""
        if self.language_action.convention != "reference":
            return self
        for name, reference in _reference_overrides().items():
            if name not in self.pretrain.methods:
                continue
            override = self.pretrain.model_overrides.get(name, {})
            want = {key: reference[key] for key in ("action_horizon", "max_token_len")}
            got = {key: override.get(key, getattr(self.model, key)) for key in want}
            if got != want:
                raise FieldError(
                    f"pretrain.model_overrides.{name}",
                    f"language_action.convention reference trains VLA-0 with {want} (vla0_replicated), got {got}",
                )
        return self


def _num(x: Any) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def _describe_error(err: dict[str, Any], section_path: tuple[str, ...] = ()) -> str:
    loc = ".".join(str(p) for p in (*section_path, *err["loc"]))
    kind, ctx, given = err["type"], err.get("ctx", {}), err.get("input")
    if kind == "extra_forbidden":
        what = "unknown key"
    elif kind == "greater_than":
        what = f"must be > {_num(ctx['gt'])}, got {given!r}"
    elif kind == "greater_than_equal":
        what = f"must be >= {_num(ctx['ge'])}, got {given!r}"
    elif kind == "less_than":
        what = f"must be < {_num(ctx['lt'])}, got {given!r}"
    elif kind == "less_than_equal":
        what = f"must be <= {_num(ctx['le'])}, got {given!r}"
    elif kind == "missing":
        what = "required key is missing"
    elif kind == "literal_error":
        what = f"must be one of {ctx.get('expected')}, got {given!r}"
    elif kind == "value_error" and isinstance(ctx.get("error"), FieldError):
        loc = ".".join(p for p in (loc, ctx["error"].field) if p)
        what = str(ctx["error"])
    else:
        msg = err["msg"][0].lower() + err["msg"][1:]
        what = f"{msg}, got {given!r}" if "input" in err and not isinstance(given, dict) else msg
    return f"{loc}: {what}" if loc else what


def format_validation_error(exc: ValidationError, section_path: tuple[str, ...] = ()) -> str:
    """One line per problem, each starting with the dotted key path."""
    return "\n".join(_describe_error(e, section_path) for e in exc.errors())


def validate_params(raw: dict[str, Any], *, source: str = "params.yaml") -> Params:
    """Validate a parsed params mapping; raise ConfigError naming each bad key path."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: expected a mapping of sections at the top level, got {type(raw).__name__}")
    try:
        return Params.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(f"{source}: invalid configuration\n{format_validation_error(exc)}") from None


def parse_yaml(text: str, source: str) -> Any:
    """yaml.safe_load, with a syntax error as one ConfigError: `<source>: line L, column C: <problem>`."""
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: {_yaml_problem(exc)}") from None


def _yaml_problem(exc: yaml.YAMLError) -> str:
    if not isinstance(exc, yaml.MarkedYAMLError) or exc.problem_mark is None:
        return f"not valid YAML: {' '.join(str(exc).split())}"
    mark = exc.problem_mark
    where = f"line {mark.line + 1}, column {mark.column + 1}"
    context = ""
    if exc.context and exc.context_mark is not None:
        context = f" ({exc.context} at line {exc.context_mark.line + 1}, column {exc.context_mark.column + 1})"
    elif exc.context:
        context = f" ({exc.context})"
    return f"{where}: not valid YAML: {exc.problem}{context}"


def load_params(path: str | Path = "params.yaml") -> Params:
    """Read and validate params.yaml."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such params file")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the params file: {exc}") from None
    raw = parse_yaml(text, str(path)) or {}
    return validate_params(raw, source=str(path))


def load_section(name: str, path: str | Path = "params.yaml") -> Any:
    """Validate the whole file (so any typo fails early) and return one section."""
    params = load_params(path)
    if name not in Params.model_fields:
        raise ConfigError(f"{path}: no section named {name!r}; known: {', '.join(Params.model_fields)}")
    return getattr(params, name)


def apply_overrides(params: Params, overrides: list[str]) -> Params:
    """Apply `section.key=value` overrides (value parsed as YAML) and re-validate."""
    raw = params.model_dump(mode="json")
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"override {item!r}: expected KEY.PATH=VALUE")
        node = raw
        *parents, leaf = key.split(".")
        for p in parents:
            if not isinstance(node.get(p), dict):
                raise ConfigError(f"override {item!r}: {p!r} is not a section")
            node = node[p]
        node[leaf] = parse_yaml(value, f"override {item!r}: value {value!r}")
    return validate_params(raw, source="overrides")


def profile_overrides(params: Params, name: str) -> list[str]:
    """The profile's overrides as `KEY.PATH=VALUE` strings (values in YAML flow style)."""
    if name not in params.profiles:
        raise ConfigError(f"profiles.{name}: no such profile; known: {', '.join(sorted(params.profiles)) or 'none'}")
    return [f"{key}={_flow(value)}" for key, value in params.profiles[name].set.items()]


def apply_profile(params: Params, name: str) -> Params:
    """params with the named profile's overrides applied and validated."""
    overrides = profile_overrides(params, name)
    try:
        return apply_overrides(params, overrides)
    except ConfigError as exc:
        raise ConfigError(f"profiles.{name}: {exc}") from None


def check_profiles(params: Params) -> None:
    """Apply each profile on its own; one ConfigError names every profile (and key path) that does not validate."""
    problems = []
    for name in params.profiles:
        try:
            apply_profile(params, name)
        except ConfigError as exc:
            problems.append(str(exc))
    if problems:
        raise ConfigError("\n".join(problems))


def _flow(value: Any) -> str:
    if isinstance(value, list):
        return "[" + ",".join(_flow(v) for v in value) + "]"
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    return str(value)


def dump_params(params: Params) -> str:
    """The resolved configuration as YAML (every default filled in)."""
    return yaml.safe_dump(params.model_dump(mode="json"), sort_keys=False)


# --------------------------------------------------------------------------------------------------
# One source of defaults: params.yaml against the models, and the models rendered as a commented params file
# --------------------------------------------------------------------------------------------------


def _full_dump(params: Params) -> dict[str, Any]:
    """params as JSON-like data, the model section expanded from its preset (every architecture key written)."""
    dump = params.model_dump(mode="json")
    if params.model.preset is not None:
        dump["model"] = deep_merge(preset_dump(params.model.preset, mode="json"), dump["model"])
    return dump


def _overridden(path: str) -> bool:
    return any(path == key or path.startswith(key + ".") for key in DEFAULT_OVERRIDES)


def default_disagreements(raw: dict[str, Any]) -> list[str]:
    """`<key path>: params.yaml <value>, default <value>` for every key of a parsed params file whose validated value
    differs from the models' default (Params()), except the declared DEFAULT_OVERRIDES. Keys the file leaves out take
    the default, so they cannot disagree."""
    given, default = _full_dump(validate_params(raw)), _full_dump(Params())
    found: list[str] = []

    def walk(raw_node: dict[str, Any], given_node: Any, default_node: Any, path: str) -> None:
        for key, value in raw_node.items():
            where = f"{path}.{key}" if path else str(key)
            if _overridden(where):
                continue
            mine = given_node.get(key, _MISSING) if isinstance(given_node, dict) else _MISSING
            theirs = default_node.get(key, _MISSING) if isinstance(default_node, dict) else _MISSING
            if isinstance(value, dict) and isinstance(mine, dict) and isinstance(theirs, dict):
                walk(value, mine, theirs, where)
            elif mine != theirs:
                shown = "no default" if theirs is _MISSING else f"default {theirs!r}"
                found.append(f"{where}: params.yaml {mine!r}, {shown}")

    walk(raw, given, default, "")
    return found


def _comment(text: str | None, indent: str) -> list[str]:
    """A field's documentation as `# ` lines, one per paragraph line, at `indent`."""
    if not text:
        return []
    width = 116 - len(indent)
    lines = [part for line in text.strip().splitlines() for part in textwrap.wrap(line.strip(), width) or [""]]
    return [f"{indent}# {line}".rstrip() for line in lines]


def _yaml_value(value: Any) -> str:
    """A value in YAML flow style on one line (`[a, b]`, `{k: v}`, `null`, `1.0e-08`)."""
    text = yaml.safe_dump(value, default_flow_style=True, width=10**9, sort_keys=False)
    return text.strip().removesuffix("...").strip()  # a bare scalar's document ends with "..."


def _render(section: Any, data: dict[str, Any], indent: str, path: str) -> list[str]:
    """`data` (a section's dump) as YAML lines, each key preceded by its field's documentation in `section` (and,
    for a declared override, params.yaml's reason)."""
    fields = type(section).model_fields if isinstance(section, Section) else {}
    lines: list[str] = []
    for key, value in data.items():
        child, where = getattr(section, key, None), f"{path}.{key}"
        if value == {} and isinstance(child, Section):
            continue  # a model section with nothing besides its preset's
        info = fields.get(key)
        lines += _comment(info.description if info else None, indent)
        if where in DEFAULT_OVERRIDES:
            lines += _comment(f"params.yaml overrides this: {DEFAULT_OVERRIDES[where]}", indent)
        if isinstance(value, dict) and value and isinstance(child, Section):
            lines += [f"{indent}{key}:", *_render(child, value, indent + "  ", where)]
        elif isinstance(value, dict) and value:
            block = yaml.safe_dump(value, default_flow_style=None, width=110, sort_keys=False).rstrip("\n")
            lines += [f"{indent}{key}:", *(f"{indent}  {line}" for line in block.splitlines())]
        else:
            lines.append(f"{indent}{key}: {_yaml_value(value)}")
    return lines


def dump_defaults(params: Params | None = None) -> str:
    """The models' defaults (or `params`) as a params file in params.yaml's section order, every key preceded by its
    field's documentation as a comment (`lap config dump`); loading it gives the same Params."""
    params = params if params is not None else Params()
    lines = ["# The models' defaults (lap/config.py and the section modules it imports): `lap config dump`."]
    for name, data in params.model_dump(mode="json").items():
        lines += ["", *_comment(Params.model_fields[name].description, "")]
        if name in DEFAULT_OVERRIDES:
            lines += _comment(f"params.yaml overrides this: {DEFAULT_OVERRIDES[name]}", "")
        if isinstance(data, dict) and data:
            lines += [f"{name}:", *_render(getattr(params, name), data, "  ", name)]
        else:
            lines.append(f"{name}: {_yaml_value(data)}")
    return "\n".join(lines) + "\n"
