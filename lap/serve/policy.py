"""Policies the server can serve: the `Policy` protocol and the LAP policy over a LapModel.

The LAP policy turns a request into a Batch through the training data path: images resized with
padding and JPEG-coded as the shards store them (lap.data.shards.samples), the prompt with the state tokens of
the normalized state (lap.language_action), and the loader's Collator (lap.data.loader) for tokens and
views; a request is one LASample, as a shard row is. The model samples a normalized chunk with the
prefix encoded once into a read-only key/value cache (LapModel.sample_actions(use_cache=True)); the
chunk is unnormalized with the checkpoint's statistics and checked by lap/serve/safety.py. With serve.robot set
the request carries the arm's joint state and the checked chunk is turned into joint-position targets
(lap/serve/ik.py, `joint_answer`), checked again against the joint limits.

Legend: B batch (concurrent requests), A action horizon, D action dim (7).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from lap import PROJECT_NAME
from lap.config import LanguageActionConfig, SafetyConfig, ServeConfig
from lap.data.collate import Collator
from lap.data.rows import encode_jpeg, resize_with_pad
from lap.language_action import (
    NormStats,
    build_prompt,
    ee_to_base,
    euler_to_matrix,
    matrix_to_euler,
    normalize,
    rot6d_to_matrix,
    state_tokens,
    unnormalize,
)
from lap.methods import registry as methods
from lap.methods.lap import LapText
from lap.methods.pi0 import NoTarget
from lap.model.guidance import FlowGuide, soft_mask
from lap.serve.ik import Arm, chunk_targets
from lap.serve.protocol import PROTOCOL_VERSION, RequestError, ServeError
from lap.serve.request import Query, Rtc, example_request, parse_request
from lap.serve.safety import apply_joint_safety, apply_safety, apply_safety_per_step
from lap.types import ACTION_DIM, STATE_DIM, Batch, LASample, Tokenizer

log = logging.getLogger(__name__)

IMAGE_KEYS = ("base_0_rgb", "left_wrist_0_rgb")
"""The camera slots the metadata advertises (openpi / LAP names)."""


@runtime_checkable
class Policy(Protocol):
    """What the server serves. `infer` raises ServeError (or any exception: an internal error) for a bad
    request; a policy may also offer `infer_batch(requests) -> list[dict | ServeError]` for batching."""

    @property
    def metadata(self) -> dict[str, Any]: ...

    def infer(self, request: dict[str, Any]) -> dict[str, Any]: ...


def resolve_device(name: str) -> torch.device:
    """auto: cuda when available, else cpu."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("serve.device is cuda but torch sees no GPU")
    return torch.device(name)


def serving_dtypes(cfg: ServeConfig, device: torch.device, checkpoint_dtype: str) -> tuple[str, str]:
    """(compute dtype, weights dtype) of cfg's "auto"s on `device` for a checkpoint trained in checkpoint_dtype."""
    compute = cfg.compute_dtype
    if compute == "auto":
        cpu_default = "bfloat16" if cfg.weights_dtype == "bfloat16" else checkpoint_dtype
        compute = "bfloat16" if device.type == "cuda" else cpu_default
    weights = cfg.weights_dtype
    if weights == "auto":  # on cuda bf16 weights halve the reads; autocast would re-cast them every call
        weights = "bfloat16" if device.type == "cuda" and compute == "bfloat16" else "float32"
    return compute, weights


def prepare_model(model: Any, cfg: ServeConfig) -> Any:
    """The model in eval mode on the configured device, dtypes and compilation (bf16 weights on cuda)."""
    device = resolve_device(cfg.device)
    compute, weights = serving_dtypes(cfg, device, model.config.compute_dtype)
    model.config = model.config.model_copy(update={"compute_dtype": compute})
    model = model.to(device)
    if weights == "bfloat16":
        model = model.to(torch.bfloat16)
    model.eval().requires_grad_(False)
    if cfg.compile:
        for layer in model.layers:
            layer.compile(mode=cfg.compile_mode, dynamic=False)
        model.vision.compile(mode=cfg.compile_mode, dynamic=False)
    return model


def chunk_response(
    actions_AD: np.ndarray, state: np.ndarray, norm: NormStats, safety: SafetyConfig, *, per_step: bool = False
) -> dict[str, Any]:
    """A normalized chunk as the server answers it: unnormalized with the checkpoint's statistics, then held to
    the safety limits around the physical `state` (UnsafeActionError in reject mode). What every policy that
    predicts normalized chunks (a model, the recorded-chunk oracle of lap/eval/oracle.py) answers with.
    per_step: the chunk holds per-step delta commands (LIBERO's, checked in their per-step form)."""
    check = apply_safety_per_step if per_step else apply_safety
    chunk, report = check(unnormalize(actions_AD, norm["actions"]), state, safety)
    return {"actions": chunk.astype(np.float32), "safety": report.to_dict()}


def joint_answer(response: dict[str, Any], q: Query, arm: Arm, safety: SafetyConfig) -> dict[str, Any]:
    """An end-effector answer (its checked cumulative chunk [H, 7]) as joint-position targets: the chunk's absolute
    targets from the request's pose, solved in turn from its joint state, held to the joint limits (safety.mode).
    "actions" becomes float32 [H, J]; the end-effector chunk stays under "ee_actions", the gripper (1 = open)
    under "gripper", the solve's errors and time under "ik"."""
    assert q.joint_position is not None  # parse_request fills it when given the arm
    ee_H7 = response["actions"].astype(np.float64)
    pos_H3, rot_H33 = chunk_targets(ee_H7, q.state)
    solution = arm.solve(q.joint_position, pos_H3, rot_H33)
    joints_HJ, report = apply_joint_safety(solution.joints_HJ, q.joint_position, arm.limits, safety)
    return {
        **response,
        "actions": joints_HJ.astype(np.float32),
        "gripper": np.clip(ee_H7[:, 6], 0.0, 1.0).astype(np.float32),
        "ee_actions": response["actions"],
        "ik": solution.to_dict(),
        "safety": {**response["safety"], **report.to_dict()},
    }


_TEXT_FIELDS = ("tokens", "token_valid", "target_mask")
"""Batch fields of width L, which requests padded to their own length differ in."""


def _cat(batches: Sequence[Batch]) -> Batch:
    """One Batch of several requests' Batches; the text fields right-padded to the widest (pad id 0, invalid)."""
    width = max(b.tokens.shape[1] for b in batches)
    fields = {f.name: [getattr(b, f.name) for b in batches] for f in dataclasses.fields(Batch)}
    for name in _TEXT_FIELDS:
        fields[name] = [torch.nn.functional.pad(v, (0, width - v.shape[1])) for v in fields[name]]
    return Batch(**{k: None if v[0] is None else torch.cat(v) for k, v in fields.items()})


def _ms(seconds: float) -> float:
    return round(seconds * 1000.0, 3)


class LapPolicy:
    """Requests -> unnormalized, safety-checked action chunks (and optionally the decoded language-action)."""

    def __init__(
        self,
        model: Any,
        tokenizer: Tokenizer,
        norm_stats: NormStats,
        *,
        cfg: ServeConfig,
        lang: LanguageActionConfig | None = None,
        info: Mapping[str, Any] | None = None,
        action_chunk: str = "cumulative",
    ) -> None:
        """action_chunk: "cumulative" (deltas from the current pose) or "per_step_delta" (LIBERO's OSC commands,
        a converted LAP-3B-Libero)."""
        mc = model.config
        if action_chunk not in ("cumulative", "per_step_delta"):
            raise ValueError(f"action_chunk: expected 'cumulative' or 'per_step_delta', got {action_chunk!r}")
        self.action_chunk = action_chunk
        self.method = methods.get(mc.variant)
        if not self.method.has_expert and self.method.answer_chunks is None:
            raise ValueError(f"variant {mc.variant!r} has no action expert and no action text to serve")
        if cfg.decode_text and not self.method.decodes_language_action:
            text_variants = methods.with_answer_text()
            raise ValueError(f"serve.decode_text needs a language-action variant {text_variants}, got {mc.variant!r}")
        for key, dim in (("state", STATE_DIM), ("actions", ACTION_DIM)):
            if norm_stats[key].dim != dim:
                raise ValueError(f"norm stats {key!r}: expected {dim} dims, got {norm_stats[key].dim}")
        self.model, self.tokenizer, self.norm, self.cfg = model, tokenizer, norm_stats, cfg
        self.lang = lang or LanguageActionConfig()
        self.info = dict(info or {})
        self.device = next(model.parameters()).device
        # The LAP prompt without a target: the Collator then writes BOS + prompt, exactly the training prefix.
        self.collator = Collator(
            tokenizer,
            NoTarget(),
            max_token_len=mc.max_token_len,
            state_bins=self.lang.state_bins,
            truncation="error",
            pad_multiple=None if cfg.compile else 16,  # a compiled server keeps one text length (no recompiles)
        )
        self.text_format = LapText(self.lang)
        # A method without flow sampling (VLA-0) answers with its chunk: the greedy answer, decoded by its format.
        self.answer_format = (
            None
            if self.method.answer_chunks is None
            else methods.make_target_format(mc.variant, lang=self.lang, horizon=mc.action_horizon, dim=mc.action_dim)
        )
        self._noise_gen = torch.Generator().manual_seed(cfg.seed)
        self.arm = None if cfg.robot is None else self._make_arm(cfg)

    def _make_arm(self, cfg: ServeConfig) -> Arm:
        """serve.robot's arm; joint-space answers are built from cumulative end-effector chunks only."""
        if self.action_chunk != "cumulative" or self.lang.convention == "reference":
            raise ValueError(
                "serve.robot: joint-space serving needs cumulative chunks and the default answer shape, got "
                f"action_chunk {self.action_chunk!r}, language_action.convention {self.lang.convention!r}"
            )
        return Arm(cfg.robot)

    @classmethod
    def from_checkpoint(
        cls, checkpoint: str | Path, cfg: ServeConfig, *, params_lang: LanguageActionConfig | None = None
    ) -> LapPolicy:
        """The policy of a training checkpoint directory (lap.train.checkpoint.load_policy: weights, tokenizer,
        statistics, config), prepared for cfg.device / compute_dtype / compile.

        The language_action settings are the checkpoint's, the ones its shards were written with; `params_lang`,
        a params file's section, is refused when it sets any of them to another value
        (lap.train.checkpoint.checkpoint_language_action), before the weights are read."""
        from lap.train.checkpoint import checkpoint_language_action, load_policy, read_config

        checkpoint_language_action(read_config(checkpoint), params_lang, what=f"serving {checkpoint}")
        device = resolve_device(cfg.device)
        loaded = load_policy(checkpoint, use_ema=cfg.use_ema, device=str(device))
        loaded = dataclasses.replace(loaded, model=prepare_model(loaded.model, cfg))
        mc = loaded.model.config
        log.info("loaded %s (%s, %s) from %s: %s weights of step %d", mc.preset, mc.variant, device, checkpoint,
                 loaded.weights["weights"], loaded.step)  # fmt: skip
        # The metadata says which weights answer: EMA (whether asked for and present) or raw, of which step.
        return cls.from_loaded(loaded, cfg, info={"checkpoint": str(checkpoint), "ema": loaded.uses_ema})

    @classmethod
    def from_loaded(cls, loaded: Any, cfg: ServeConfig, *, info: Mapping[str, Any] | None = None) -> LapPolicy:
        """A loaded checkpoint (lap.train.checkpoint.LoadedPolicy) with its own language_action settings, chunk
        format (`lap convert` tags LAP-3B-Libero per_step_delta) and weights record; its model as it is."""
        return cls(
            loaded.model, loaded.tokenizer, loaded.norm_stats, cfg=cfg, lang=loaded.config.language_action,
            info={**(info or {}), "weights": loaded.weights},
            action_chunk=loaded.config.tags.get("action_chunk", "cumulative"),
        )  # fmt: skip

    @property
    def metadata(self) -> dict[str, Any]:
        mc = self.model.config
        return {
            "server": PROJECT_NAME,
            "protocol_version": PROTOCOL_VERSION,
            "preset": mc.preset,
            "variant": mc.variant,
            "action_horizon": mc.action_horizon,
            "action_dim": mc.action_dim,
            "image_size": mc.vision.image_size,
            "image_keys": list(IMAGE_KEYS),
            "state_dim": STATE_DIM,
            "num_steps": self.cfg.num_steps,
            "use_cache": self.cfg.use_cache,
            "device": self.device.type,
            "compute_dtype": mc.compute_dtype,
            "weights_dtype": str(next(self.model.parameters()).dtype).removeprefix("torch."),
            "decode_text": self.cfg.decode_text,
            "default_frame": self.cfg.default_frame,
            "action_chunk": self.action_chunk,
            "language_action_convention": self.lang.convention,
            "safety": self.cfg.safety.model_dump(mode="json"),
            **({} if self.arm is None else {"action_space": "joint", "robot": self.arm.metadata()}),
            **self.info,
        }

    # -- request -> Batch (the training data path) ------------------------------------------------

    def to_sample(self, q: Query) -> LASample:
        """The request as the LASample a shard row of this observation would be (no target)."""
        size, quality = self.model.config.vision.image_size, self.cfg.jpeg_quality
        state_n = normalize(q.state, self.norm["state"])
        if self.answer_format is not None:
            prompt = self.answer_format.prompt(q.prompt)  # its training prompt (VLA-0: no state tokens, no frame)
        else:
            tokens = state_tokens(state_n, self.lang.state_bins) if self.lang.prompt_state else None
            prompt = build_prompt(q.prompt, q.frame, tokens, convention=self.lang.convention)
        wrist = None if q.image_wrist is None else encode_jpeg(resize_with_pad(q.image_wrist, size), quality)
        horizon = self.model.config.action_horizon
        return LASample(
            dataset="serve",
            embodiment="",
            episode_id="request",
            t=0,
            fps=0.0,
            instruction=q.prompt,
            frame=q.frame,
            prompt=prompt,
            target_text="",
            motion=np.zeros(ACTION_DIM, np.float32),
            actions=np.zeros((horizon, ACTION_DIM), np.float32),
            state=state_n.astype(np.float32),
            raw_state=q.state.astype(np.float32),
            idle=False,
            is_vqa=False,
            image_primary=encode_jpeg(resize_with_pad(q.image_primary, size), quality),
            image_wrist=wrist,
        )

    def to_batch(self, q: Query) -> Batch:
        """One request's Batch (CPU). RequestError when the prompt does not fit max_token_len."""
        try:
            return self.collator.collate([self.to_sample(q)])
        except ValueError as exc:
            raise RequestError(f"prompt: {exc}") from None

    def _noise(self, q: Query) -> torch.Tensor:
        shape = (self.model.config.action_horizon, self.model.config.action_dim)
        gen = self._noise_gen if q.noise_seed is None else torch.Generator().manual_seed(q.noise_seed)
        return torch.randn(shape, generator=gen)

    # -- inference --------------------------------------------------------------------------------

    def infer(self, request: dict[str, Any]) -> dict[str, Any]:
        """One request -> {"actions": float32 [A, 7], "safety", "policy_timing", and "text" if decoded}."""
        (out,) = self.infer_batch([request])
        if isinstance(out, ServeError):
            raise out
        return out

    def infer_batch(self, requests: Sequence[Any]) -> list[dict[str, Any] | ServeError]:
        """Each request's response or its error; the valid ones run through the model as one batch."""
        start = time.perf_counter()
        out: list[dict[str, Any] | ServeError | None] = [None] * len(requests)
        queries, batches, slots = [], [], []
        for i, request in enumerate(requests):
            try:
                q = parse_request(request, default_frame=self.cfg.default_frame, arm=self.arm)
                variant = self.model.config.variant
                if q.decode_text and not self.method.decodes_language_action:
                    raise RequestError(f"decode_text: variant {variant!r} has no language-action text to decode")
                if q.decode_text and not (self.cfg.decode_text or self.cfg.allow_request_decode_text):
                    raise RequestError(
                        "decode_text: this server does not decode text on request (serve.decode_text and "
                        "serve.allow_request_decode_text are false)"
                    )
                if q.rtc is not None:
                    self._check_rtc(q.rtc)
                batches.append(self.to_batch(q))
                queries.append(q)
                slots.append(i)
            except ServeError as exc:
                out[i] = exc
        if queries:
            prep = time.perf_counter()
            actions_BAD, texts = self._run(queries, batches)
            ran = time.perf_counter()
            for b, (i, q) in enumerate(zip(slots, queries, strict=True)):
                out[i] = self._respond(q, actions_BAD[b], texts.get(b))
            timing = {"preprocess_ms": _ms(prep - start), "model_ms": _ms(ran - prep), "batch_size": len(queries)}
            for i in slots:
                if isinstance(out[i], dict):
                    out[i]["policy_timing"] = {**timing, "infer_ms": _ms(time.perf_counter() - start)}
        return out

    def _check_rtc(self, rtc: Rtc) -> None:
        horizon = self.model.config.action_horizon
        if self.answer_format is not None or self.action_chunk != "cumulative" or self.arm is not None:
            raise RequestError("rtc: real-time chunking needs a flow policy answering cumulative end-effector chunks")
        if len(rtc.prev_actions) > horizon:
            raise RequestError(f"rtc/prev_actions: {len(rtc.prev_actions)} actions, more than the horizon {horizon}")

    def _guide(self, queries: Sequence[Query]) -> FlowGuide | None:
        """The requests' rtc fields as one FlowGuide (rows without rtc weigh 0: unguided), or None if none asks."""
        if all(q.rtc is None for q in queries):
            return None
        horizon, dim = self.model.config.action_horizon, self.model.config.action_dim
        target_BAD = np.zeros((len(queries), horizon, dim), np.float32)
        weight_BA = torch.zeros(len(queries), horizon)
        for b, q in enumerate(queries):
            if q.rtc is not None:
                prev_K7 = reexpress_chunk(q.rtc.prev_actions, q.rtc.prev_state, q.state)
                target_BAD[b, : len(prev_K7)] = normalize(prev_K7, self.norm["actions"])
                weight_BA[b] = soft_mask(horizon, q.rtc.delay_steps, len(prev_K7))
        target = torch.from_numpy(target_BAD).to(self.device)
        return FlowGuide(target, weight_BA.to(self.device), beta=self.cfg.rtc_beta)

    def _run(self, queries: Sequence[Query], batches: Sequence[Batch]) -> tuple[np.ndarray, dict[int, str]]:
        guide = None if self.method.answer_chunks is not None else self._guide(queries)
        # Guidance differentiates through the expert, which inference mode forbids; no_grad allows it.
        with torch.inference_mode() if guide is None else torch.no_grad():
            return self._sample(queries, batches, guide)

    def _sample(
        self, queries: Sequence[Query], batches: Sequence[Batch], guide: FlowGuide | None
    ) -> tuple[np.ndarray, dict[int, str]]:
        batch = _cat(batches).to(self.device)
        if self.method.answer_chunks is not None:
            return self.method.answer_chunks(self.model, self.tokenizer, batch, self.answer_format)
        noise_BAD = torch.stack([self._noise(q) for q in queries]).to(self.device)
        actions_BAD = self.model.sample_actions(
            batch, num_steps=self.cfg.num_steps, noise=noise_BAD, use_cache=self.cfg.use_cache, guide=guide
        )
        texts = {}
        wants = [self.cfg.decode_text if q.decode_text is None else q.decode_text for q in queries]
        decode = [b for b, want in enumerate(wants) if want]
        if decode:
            rows = torch.tensor(decode, device=self.device)
            sub = Batch(**{f.name: _rows(getattr(batch, f.name), rows) for f in dataclasses.fields(Batch)})
            ids = self.model.generate(sub, max_new_tokens=self.cfg.max_new_tokens).cpu().tolist()
            texts = {b: self.tokenizer.decode(row).strip() for b, row in zip(decode, ids, strict=True)}
        return actions_BAD.float().cpu().numpy(), texts

    def _respond(self, q: Query, actions_AD: np.ndarray, text: str | None) -> dict[str, Any] | ServeError:
        unparsed = self.answer_format is not None and bool(np.isnan(actions_AD).any())
        try:
            if unparsed:  # hold: no motion, the gripper as it is (a failed answer never moves the robot)
                hold = np.zeros_like(actions_AD)
                hold[:, -1] = q.state[-1]
                chunk, report = apply_safety(hold, q.state, self.cfg.safety)
                response: dict[str, Any] = {"actions": chunk.astype(np.float32), "safety": report.to_dict()}
            else:
                per_step = self.action_chunk == "per_step_delta"
                response = chunk_response(actions_AD, q.state, self.norm, self.cfg.safety, per_step=per_step)
            if self.arm is not None:
                response = joint_answer(response, q, self.arm, self.cfg.safety)
        except ServeError as exc:
            return exc
        if self.answer_format is not None:
            response["text"] = text
            if unparsed:
                try:
                    self.answer_format.decode_text(text or "")
                except ValueError as exc:
                    response["text_error"] = str(exc)
            return response
        if text is not None:
            response["text"] = text
            try:
                response["text_motion"] = self.text_format.decode_text(text).astype(np.float32)
            except ValueError as exc:
                response["text_error"] = str(exc)
        if self.lang.convention == "reference":
            return reference_answer(response, q.state)
        return response

    def warmup(self) -> None:
        """Inference on example observations: allocates buffers and, when compiled, compiles every batch
        size the server can form (1..max_batch_size), so no client waits for a compilation."""
        sizes = range(1, self.cfg.max_batch_size + 1) if self.cfg.compile else (1,)
        for n in sizes:
            for out in self.infer_batch([example_request(self.metadata, seed=i) for i in range(n)]):
                if isinstance(out, ServeError):
                    raise out


def reexpress_chunk(prev_K7: np.ndarray, prev_state: np.ndarray, state: np.ndarray) -> np.ndarray:
    """Cumulative actions [K, 7] answered for prev_state as the same absolute targets relative to `state`:
    [p_k - p_t, euler_xyz(R_t^T R_k), gripper] (lap.sim.env.chunk_targets' action space)."""
    pos_K3, rot_K33 = chunk_targets(prev_K7, prev_state)
    out = np.empty_like(prev_K7)
    out[:, :3] = pos_K3 - state[:3]
    out[:, 3:6] = matrix_to_euler(rot6d_to_matrix(state[3:9]).T @ rot_K33, "xyz")
    out[:, 6] = prev_K7[:, 6]
    return out


def reference_answer(response: dict[str, Any], state: np.ndarray) -> dict[str, Any]:
    """The reference server's answer shape (`language_action.convention: reference`, docs/serving.md).

    Flow mode: {"actions": chunk [A, 7], "reasoning": None}. Text mode (a decoded language-action): as the
    reference's ARPolicy, {"actions": the 7-vector the text states, taken from the end-effector frame to the
    base frame with the request's state (the reference does so whatever frame the prompt named), "reasoning":
    text}; the flow chunk stays under "chunk". A text that does not parse answers a hold (no motion, the
    request's gripper) and keeps "text_error". The other keys (safety, timings) are kept."""
    text = response.pop("text", None)
    if text is None:
        return {**response, "reasoning": None}
    motion = response.pop("text_motion", None)
    vector = np.zeros(ACTION_DIM, np.float32)
    vector[-1] = state[-1]
    if motion is not None:
        dp, dR = ee_to_base(motion[:3], euler_to_matrix(motion[3:6], "xyz"), rot6d_to_matrix(state[3:9]))
        vector[:3], vector[3:6] = dp, matrix_to_euler(dR, "xyz")
        vector[6] = state[-1] if np.isnan(motion[6]) else motion[6]
    return {**response, "chunk": response["actions"], "actions": vector, "reasoning": text}


def _rows(value: Any, rows: torch.Tensor) -> Any:
    return None if value is None else value.index_select(0, rows.to(value.device))
