"""The LAP vision-language-action model: a VLM and a flow-matching action expert sharing attention.

Sequence: [image tokens of every view][text: BOS, prompt, answer, EOS, pads][A action tokens].
The VLM (stream 0) reads images and text and is trained with cross-entropy on the answer; the
expert (stream 1) reads noisy actions and the VLM's keys/values and is trained with flow matching.
Variants (ModelConfig.variant) only switch which streams and losses exist:

    variant      answer (CE)            expert   knowledge insulation
    lap          language-action text   yes      yes
    pi05_fast    FAST tokens            yes      yes
    pi0          -                      yes      no
    vla0         VLA-0 digits           -        -
    lap_cotrain  language-action + VQA  yes      yes   (VQA samples come with flow_weight 0)

Legend: B batch, V views, L text tokens, P prefix tokens (images + text), A actions, D action dim,
M supervised answer tokens, N generated tokens.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging

import torch
from torch import Tensor, nn

from lap.model import masks, sizes
from lap.model.attention import prepare_mask
from lap.model.config import ModelConfig, derive, get_preset
from lap.model.flow import ActionHead, interpolate, sample_time
from lap.model.gemma import AdaRMSNorm, RMSNorm, rope_tables
from lap.model.guidance import FlowGuide, guided_velocity
from lap.model.losses import TokenClasses, answer_rows, ce_loss, flow_loss, token_metrics
from lap.model.mot import EXPERT, VLM, JointLayer, PrefixCache, Stream
from lap.model.vision import Projector, VisionTower
from lap.types import Batch, Tokenizer

log = logging.getLogger(__name__)

StreamInput = tuple[Tensor, Tensor | None, masks.Tokens]
"""(residual stream [B, T, width], adaRMS condition or None, token attributes)."""


def init_std(module: nn.Linear | nn.Conv2d | nn.Embedding) -> float:
    """fan_in ** -0.5: the input width of a linear layer or embedding row, channels x kernel of a conv."""
    fan_in = module.embedding_dim if isinstance(module, nn.Embedding) else module.weight[0].numel()
    return float(fan_in) ** -0.5


class LapModel(nn.Module):
    """Build with `build_model`. Module tree: vision, projector, embed, layers[i].{vlm,expert}, vlm_norm,
    expert_norm, action_head. The VLM is vision + projector + embed + layers[i].vlm + vlm_norm."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        cfg = self.config = config
        self.vision = VisionTower(cfg.vision)
        self.projector = Projector(cfg.vision, cfg.vlm.width, gemma3=cfg.family == "gemma3")
        self.embed = nn.Embedding(cfg.vocab_size, cfg.vlm.width)
        self.layers = nn.ModuleList(JointLayer(cfg, i) for i in range(cfg.vlm.depth))
        self.vlm_norm = RMSNorm(cfg.vlm.width)
        if cfg.has_expert:
            self.expert_norm = AdaRMSNorm(cfg.expert.width, cfg.expert.width)
            self.action_head = ActionHead(cfg.action_dim, cfg.expert.width)
        # Gemma's ids, which train_tokenizer also uses; attach_tokenizer replaces them.
        self.eos_id, self.pad_id = 1, 0
        self.token_classes: TokenClasses | None = None
        if not self.embed.weight.is_meta:  # on meta there is nothing to fill: call it after to_empty()
            self.reset_parameters()

    def reset_parameters(self) -> None:
        """Normal weights (std config.init_std, else fan_in ** -0.5), zero biases, norms at identity, adaRMS
        modulation at zero, positions at std 0.02, the keypoint temperature at its configured start."""
        for module in self.modules():
            if isinstance(module, nn.Linear | nn.Conv2d | nn.Embedding):
                nn.init.normal_(module.weight, std=self.config.init_std or init_std(module))
            if isinstance(module, nn.Linear | nn.Conv2d) and module.bias is not None:
                nn.init.zeros_(module.bias)
            if isinstance(module, nn.LayerNorm):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)
            if isinstance(module, RMSNorm):
                nn.init.zeros_(module.weight)
            if isinstance(module, AdaRMSNorm):
                nn.init.zeros_(module.modulation.weight)
                nn.init.zeros_(module.modulation.bias)
        nn.init.normal_(self.vision.pos_embed, std=0.02)
        if self.projector.keypoint_temperature is not None:
            nn.init.constant_(self.projector.keypoint_temperature, self.config.vision.keypoint_temperature)

    def attach_tokenizer(self, tokenizer: Tokenizer) -> None:
        """Take EOS/pad ids and the number/direction token classes from the tokenizer the data uses."""
        from lap.model.tokenizer import vocabulary_pieces

        if tokenizer.vocab_size != self.config.vocab_size:
            raise ValueError(
                f"tokenizer vocab_size {tokenizer.vocab_size} != model vocab_size {self.config.vocab_size}"
            )
        self.eos_id, self.pad_id = tokenizer.eos_id, tokenizer.pad_id
        self.token_classes = TokenClasses.from_pieces(vocabulary_pieces(tokenizer))

    # -- public API ---------------------------------------------------------------------------------

    def compute_loss(
        self, batch: Batch, *, noise: Tensor | None = None, time: Tensor | None = None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """total = flow + language_loss_weight * CE, and detached metrics (losses and token accuracies)."""
        flow, ce, metrics = self.losses(batch, noise=noise, time=time)
        total = flow + self.config.language_loss_weight * ce
        return total, {"flow_loss": flow.detach(), "ce_loss": ce.detach(), **metrics}

    def losses(
        self, batch: Batch, *, noise: Tensor | None = None, time: Tensor | None = None
    ) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        """(flow loss, CE loss, token metrics) from one joint forward; a variant's missing loss is 0."""
        cfg = self.config
        self._check_batch(batch)
        x_t = target_u = None
        if cfg.has_expert:
            actions = batch.actions.float()
            noise = torch.randn_like(actions) if noise is None else noise
            if time is None:
                time = sample_time(batch.batch_size, cfg.time_beta, cfg.time_min, device=actions.device)
            x_t, target_u = interpolate(actions, noise, time)
        with self._autocast():
            h_pre, v_BAD = self._joint(batch, x_t, time)
            zero = torch.zeros((), device=h_pre.device)
            flow = zero if v_BAD is None else flow_loss(v_BAD, target_u, batch.flow_weight.float())
            if not cfg.has_ce:
                nan = torch.full((), float("nan"), device=h_pre.device)
                return flow, zero, {f"{k}token_accuracy": nan for k in ("", "number_", "direction_")}
            return (flow, *self._ce(h_pre, batch))

    def velocity(self, batch: Batch, x_t: Tensor, time: Tensor) -> Tensor:
        """float32 [B, A, D]: the expert's velocity at (x_t, t) in the training forward (answer tokens present)."""
        if not self.config.has_expert:
            raise ValueError("variant vla0 has no action expert")
        self._check_batch(batch, need_actions=False)
        with self._autocast():
            return self._joint(batch, x_t.float(), time)[1]

    def training_tokens(self, batch: Batch) -> masks.Tokens:
        """Token attributes of the variant's training sequence: images + text, then actions if it has an expert."""
        prefix = self._prefix_tokens(batch, keep_answer=self.config.has_ce)
        if not self.config.has_expert:
            return prefix
        return masks.Tokens.cat([prefix, masks.action_tokens(prefix, self.config.action_horizon)])

    @torch.no_grad()
    def sample_actions(
        self,
        batch: Batch,
        *,
        num_steps: int = 10,
        noise: Tensor | None = None,
        use_cache: bool = True,
        guide: FlowGuide | None = None,
    ) -> Tensor:
        """Euler-integrate the flow from noise (t = 1) to actions (t = 0): [B, A, D] normalized actions.

        The prefix (images + prompt; any answer tokens are ignored) is encoded once into a read-only
        key/value cache; use_cache=False re-encodes it jointly with the actions at every step.
        guide (real-time chunking) pulls the chunk's first actions toward a target with PiGDM guidance:
        v <- v - min(beta, ((1 - t)^2 + t^2) / (t (1 - t))) e^T dA_hat/dx with A_hat = x - t v and
        e = (Y - A_hat) W, the paper's weight in this time convention (derived in lap/model/guidance.py);
        it costs one backward pass through the expert per step.
        """
        cfg = self.config
        if not cfg.has_expert:
            raise ValueError("variant vla0 has no action expert; decode its digits from generate()")
        self._check_batch(batch, need_actions=False)
        shape = (batch.batch_size, cfg.action_horizon, cfg.action_dim)
        if guide is not None and guide.target_BAD.shape != shape:
            raise ValueError(f"guide target {tuple(guide.target_BAD.shape)} != chunk shape {shape}")
        x_BAD = torch.randn(shape, device=batch.tokens.device) if noise is None else noise.float()
        with self._autocast():
            x_pre, tok_pre = self._prefix(batch, keep_answer=False)
            cache = self._run([(x_pre, None, tok_pre), None], keep_kv=True)[1] if use_cache else None
            prefix = None if use_cache else (x_pre, None, tok_pre)
            streams = None  # masks and RoPE tables do not change between steps: built once

            def velocity(x: Tensor, t_B: Tensor) -> Tensor:
                nonlocal streams
                x_in, cond, tok_act = self._suffix(tok_pre, x, t_B)
                if streams is None:
                    streams = self._streams([prefix, (x_in, cond, tok_act)], cache)
                streams[EXPERT] = dataclasses.replace(streams[EXPERT], x=x_in, cond=cond)
                (_, h_act), _ = self._layers(list(streams), cache)
                return self._velocity_out(h_act, cond)

            for step in range(num_steps):
                t_B = torch.full((shape[0],), 1.0 - step / num_steps, device=x_BAD.device)
                if guide is None:
                    v_BAD = velocity(x_BAD, t_B)
                else:
                    v_BAD = guided_velocity(functools.partial(velocity, t_B=t_B), x_BAD, 1.0 - step / num_steps, guide)
                x_BAD = x_BAD - v_BAD / num_steps
        return x_BAD

    @torch.no_grad()
    def generate(self, batch: Batch, *, max_new_tokens: int) -> Tensor:
        """Greedy answer after the prompt (token_valid & ~target_mask): int64 [B, N], N <= max_new_tokens.

        Each row ends with its EOS and then pad_id; decoding stops once every row has emitted EOS.
        """
        if not self.config.has_ce:
            raise ValueError("variant pi0 trains no answer tokens to decode")
        self._check_batch(batch, need_actions=False)
        with self._autocast():
            x_pre, tok_pre = self._prefix(batch, keep_answer=False)
            (h_pre, _), cache = self._run([(x_pre, None, tok_pre), None], keep_kv=True)
            prompt_BL = batch.token_valid & ~batch.target_mask
            if not bool(prompt_BL.any(dim=1).all()):
                raise ValueError("generate: every sample needs at least one prompt token (BOS)")
            last_B = h_pre.shape[1] - batch.tokens.shape[1] + prompt_BL.long().cumsum(1).argmax(1)
            next_B = self.logits(self.vlm_norm(h_pre[torch.arange(batch.batch_size), last_B])).argmax(-1)
            return self._decode(next_B, cache, tok_pre.valid.sum(1), max_new_tokens)

    @torch.no_grad()
    def answer_embeddings(self, batch: Batch) -> Tensor:
        """float32 [B, vlm.width]: mean pre-logit VLM hidden state over each sample's answer tokens (0 if none)."""
        h_BPD = self.vlm_hidden(batch).float()
        answer_BL = (batch.target_mask & batch.token_valid).float()
        h_BLD = h_BPD[:, h_BPD.shape[1] - answer_BL.shape[1] :]
        return (h_BLD * answer_BL[..., None]).sum(1) / answer_BL.sum(1, keepdim=True).clamp(min=1)

    def vlm_hidden(self, batch: Batch) -> Tensor:
        """[B, P, vlm.width] final-normed VLM states of images + text (answer tokens causal), no expert."""
        self._check_batch(batch, need_actions=False)
        with self._autocast():
            x_pre, tok_pre = self._prefix(batch, keep_answer=True)
            (h_pre, _), _ = self._run([(x_pre, None, tok_pre), None])
            return self.vlm_norm(h_pre)

    def logits(self, h: Tensor) -> Tensor:
        """Next-token logits from final-normed VLM states (the head is tied to the embedding)."""
        return nn.functional.linear(h, self.embed.weight).float()

    # -- sizes --------------------------------------------------------------------------------------

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per part: vision_tower, projector, language_model, vlm (their sum), expert, total."""
        return sizes.parameter_counts(self)

    def num_parameters(self) -> int:
        return sizes.parameter_counts(self)["total"]

    def flops_per_sample(self, num_text_tokens: int, *, num_answer_tokens: int = 0, training: bool = True) -> float:
        """Matmul FLOPs of one sample with L text tokens, M of them answers (formula: lap/model/sizes.py)."""
        return sizes.flops_per_sample(self, num_text_tokens, num_answer_tokens=num_answer_tokens, training=training)

    # -- internals ----------------------------------------------------------------------------------

    def compile_blocks(self) -> None:
        """torch.compile each joint layer and the vision tower in place (regional compilation)."""
        for layer in self.layers:
            layer.compile()
        self.vision.compile()

    def _autocast(self) -> contextlib.AbstractContextManager:
        """bfloat16 autocast for every public forward when compute_dtype asks for it."""
        if self.config.compute_dtype != "bfloat16":
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.embed.weight.device.type, dtype=torch.bfloat16)

    def _check_batch(self, batch: Batch, *, need_actions: bool = True) -> None:
        cfg, v = self.config, self.config.vision
        want = (cfg.num_views, v.image_size, v.image_size, 3)
        if batch.images.dtype != torch.uint8 or tuple(batch.images.shape[1:]) != want:
            got = f"{batch.images.dtype} {tuple(batch.images.shape)}"
            raise ValueError(f"Batch.images: expected uint8 [B, {', '.join(map(str, want))}], got {got}")
        if int(batch.tokens.max()) >= cfg.vocab_size or int(batch.tokens.min()) < 0:
            raise ValueError(f"Batch.tokens: ids must lie in [0, {cfg.vocab_size}), got max {int(batch.tokens.max())}")
        want_actions = (cfg.action_horizon, cfg.action_dim)
        if need_actions and cfg.has_expert and tuple(batch.actions.shape[1:]) != want_actions:
            raise ValueError(
                f"Batch.actions: expected [B, {want_actions[0]}, {want_actions[1]}], got {tuple(batch.actions.shape)}"
            )

    def _prefix(self, batch: Batch, *, keep_answer: bool) -> tuple[Tensor, masks.Tokens]:
        """Image and text embeddings [B, P, width] and their token attributes."""
        b, num_views, h, w, c = batch.images.shape
        pixels = batch.images.reshape(b * num_views, h, w, c).permute(0, 3, 1, 2).float() / 127.5 - 1.0
        images = self.projector(self.vision(pixels.to(self.vision.pos_embed.dtype)))
        text = self.embed(batch.tokens) * self.config.vlm.width**0.5
        x = torch.cat([images.reshape(b, -1, images.shape[-1]).to(text.dtype), text], dim=1)
        return x, self._prefix_tokens(batch, keep_answer=keep_answer)

    def _prefix_tokens(self, batch: Batch, *, keep_answer: bool) -> masks.Tokens:
        n = self.config.vision.num_tokens
        return masks.prefix_tokens(batch.image_valid, n, batch.token_valid, batch.target_mask, keep_answer=keep_answer)

    def _joint(self, batch: Batch, x_t: Tensor | None, time: Tensor | None) -> tuple[Tensor, Tensor | None]:
        """VLM states [B, P, width] and, given noisy actions, the expert's velocity, from one joint forward."""
        x_pre, tok_pre = self._prefix(batch, keep_answer=self.config.has_ce)
        suffix = None if x_t is None else self._suffix(tok_pre, x_t, time)
        (h_pre, h_act), _ = self._run([(x_pre, None, tok_pre), suffix])
        return h_pre, None if suffix is None else self._velocity_out(h_act, suffix[1])

    def _suffix(self, prefix: masks.Tokens, noisy_BAD: Tensor, t_B: Tensor) -> StreamInput:
        x_BAE, cond_BE = self.action_head.embed(noisy_BAD, t_B)
        return x_BAE.to(self.embed.weight.dtype), cond_BE, masks.action_tokens(prefix, noisy_BAD.shape[1])

    def _velocity_out(self, h_BAE: Tensor, cond_BE: Tensor) -> Tensor:
        return self.action_head.velocity(self.expert_norm(h_BAE, cond_BE)[0])

    def _ce(self, h_pre: Tensor, batch: Batch) -> tuple[Tensor, dict[str, Tensor]]:
        sample_M, pos_M = self._answer_positions(batch)
        h_text = h_pre[:, h_pre.shape[1] - batch.tokens.shape[1] :]
        logits_MV = self.logits(self.vlm_norm(h_text[sample_M, pos_M]))
        targets_M = batch.tokens[sample_M, pos_M + 1]
        ce = ce_loss(logits_MV, targets_M, sample_M, batch.ce_weight.float())
        return ce, token_metrics(logits_MV.detach(), targets_M, sample_M, batch.ce_weight, self.token_classes)

    def _answer_positions(self, batch: Batch) -> tuple[Tensor, Tensor]:
        """int64 [M] each: sample and text position of every row that predicts an answer token.

        The one data-dependent shape of a training forward (M depends on the tokens); lap.train.plan
        computes it from the real batch and hands it to the fake-tensor step."""
        return answer_rows(batch.token_valid, batch.target_mask).nonzero(as_tuple=True)

    def _decode(self, next_B: Tensor, cache: PrefixCache, start_B: Tensor, max_new_tokens: int) -> Tensor:
        out, done_B = [], torch.zeros_like(next_B, dtype=torch.bool)
        for step in range(max_new_tokens):
            out.append(torch.where(done_B, torch.full_like(next_B, self.pad_id), next_B))
            done_B = done_B | (next_B == self.eos_id)
            if bool(done_B.all()) or step == max_new_tokens - 1:
                break
            x = self.embed(next_B[:, None]) * self.config.vlm.width**0.5
            (h, _), cache = self._run(
                [(x, None, masks.answer_tokens((start_B + step)[:, None])), None], cache, keep_kv=True
            )
            next_B = self.logits(self.vlm_norm(h[:, 0])).argmax(-1)
        return torch.stack(out, dim=1)

    def _run(
        self, inputs: list[StreamInput | None], cache: PrefixCache | None = None, *, keep_kv: bool = False
    ) -> tuple[list[Tensor | None], PrefixCache | None]:
        """All layers over the present streams (and the cache); returns their outputs and, with keep_kv,
        the cache extended by the VLM stream's keys and values."""
        outputs, kv = self._layers(self._streams(inputs, cache), cache, keep_kv=keep_kv)
        if not keep_kv:
            return outputs, None
        tok = inputs[VLM][2]
        if cache is None:
            return outputs, PrefixCache(tuple(kv[0]), tuple(kv[1]), tok)
        return outputs, cache.extend(*kv, tok)

    def _layers(
        self, streams: list[Stream | None], cache: PrefixCache | None, *, keep_kv: bool = False
    ) -> tuple[list[Tensor | None], tuple[list[Tensor], list[Tensor]]]:
        """Every joint layer; returns the stream outputs and (with keep_kv) the VLM keys/values per layer."""
        new_keys, new_values = [], []
        for i, layer in enumerate(self.layers):
            cached_kv = None if cache is None else (cache.keys[i], cache.values[i])
            xs, vlm_kv = layer(streams, cached_kv, insulate=self.config.insulate, backend=self.config.attention)
            streams = [None if s is None else dataclasses.replace(s, x=x) for s, x in zip(streams, xs, strict=True)]
            if keep_kv:
                new_keys.append(vlm_kv[0])
                new_values.append(vlm_kv[1])
        return [None if s is None else s.x for s in streams], (new_keys, new_values)

    def _streams(self, inputs: list[StreamInput | None], cache: PrefixCache | None) -> list[Stream | None]:
        """Per-stream RoPE tables and rows of the block mask (global and, for Gemma3, local layers)."""
        cfg = self.config
        present = [inp[2] for inp in inputs if inp is not None]
        keys = masks.Tokens.cat(([] if cache is None else [cache.tokens]) + present)
        has_local = any(layer.is_local for layer in self.layers)
        streams: list[Stream | None] = [None, None]
        for i, inp in enumerate(inputs):
            if inp is None:
                continue
            x, cond, tok = inp
            rows = masks.allowed(tok, keys)
            rope = {False: rope_tables(tok.pos, cfg.vlm.head_dim, cfg.rope_base, cfg.rope_scale)}
            stream_masks = {False: prepare_mask(masks.finite_rows(rows), cfg.attention)}
            if has_local:
                window = (cfg.vlm if i == VLM else cfg.expert).sliding_window
                rope[True] = rope_tables(tok.pos, cfg.vlm.head_dim, cfg.rope_local_base)
                local = masks.within_window(rows, tok, keys, window)
                stream_masks[True] = prepare_mask(masks.finite_rows(local), cfg.attention)
            streams[i] = Stream(x=x, cond=cond, rope=rope, masks=stream_masks)
        return streams


def build_model(
    preset: str | ModelConfig,
    device: str | torch.device = "meta",
    *,
    variant: str | None = None,
    tokenizer: Tokenizer | None = None,
) -> LapModel:
    """The model of a preset name or a ModelConfig, built on `device` ("meta" allocates nothing)."""
    cfg = get_preset(preset) if isinstance(preset, str) else preset
    if variant is not None:
        cfg = derive(cfg, variant=variant)
    with torch.device(device):
        model = LapModel(cfg)
    if tokenizer is not None:
        model.attach_tokenizer(tokenizer)
    if cfg.compile:
        model.compile_blocks()
    log.debug("built %s (%s) on %s: %d parameters", cfg.preset, cfg.variant, device, model.num_parameters())
    return model
