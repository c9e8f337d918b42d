"""The reference's (lihzha/lap, openpi pi0.5) parameter tree: read it, infer its architecture, map it onto LapModel.

A released checkpoint (LAP-3B, LAP-3B-Libero) stores its weights as an orbax PyTree checkpoint under
`params/`: one array per leaf, keys ("params", *path, "value"), depth stacked on a leading axis, OCDBT +
zarr files read here with tensorstore (no JAX). The tree (openpi's pi0.5 model, action_dim 7):

    PaliGemma/img/...                 SigLIP: embedding (conv), pos_embedding, Transformer/encoderblock/*
                                      (stacked), Transformer/encoder_norm, head (the projector)
    PaliGemma/llm/embedder/input_embedding           the token embedding, tied to the LM head
    PaliGemma/llm/layers/{attn,mlp,pre_*_norm}       the VLM, stacked over depth
    PaliGemma/llm/layers/{attn/*_1,mlp_1,pre_*_norm_1}   the action expert (adaRMS norms: Dense_0)
    PaliGemma/llm/final_norm, final_norm_1
    action_in_proj, action_out_proj, time_mlp_in, time_mlp_out

Einsum weights keep their head axes ([N, D, H] queries, [2, K, D, H] keys/values, [N, H, D] outputs,
[2, D, F] gate/up); Dense kernels are [in, out]. Every leaf maps to exactly one set of our parameters;
a leaf left over, a parameter left unfilled or a shape that differs is an error listing all of them.

Legend: L layers, N query heads, K key/value heads, H head dim, D VLM width, E expert width, F MLP
width, W vision width, P patches, p patch side, V vocabulary, A action dim.
"""

from __future__ import annotations

import ast
import json
import math
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from lap.model.config import DecoderConfig, ModelConfig, VisionConfig
from lap.model.weights import raise_if_bad

LeafPath = tuple[str, ...]
"""A leaf's path inside the stored tree, without the leading "params" and the trailing "value"."""
Transform = Callable[[Tensor], Tensor]

_LLM, _IMG = ("PaliGemma", "llm"), ("PaliGemma", "img")
_ENC = (*_IMG, "Transformer", "encoderblock")


# --------------------------------------------------------------------------------------------------
# Reading an orbax checkpoint (tensorstore)
# --------------------------------------------------------------------------------------------------


def _leaf_paths(params_dir: Path) -> list[tuple[str, ...]]:
    meta = params_dir / "_METADATA"
    if not meta.is_file():
        raise FileNotFoundError(f"{params_dir}: no _METADATA (not an orbax PyTree checkpoint directory)")
    tree = json.loads(meta.read_text()).get("tree_metadata")
    if not isinstance(tree, dict):
        raise ValueError(f"{meta}: no tree_metadata (orbax PyTree metadata expected)")
    return [tuple(str(k) for k in ast.literal_eval(key)) for key in tree]


def _kvstore(params_dir: Path, name: str) -> dict[str, Any]:
    base = f"file://{params_dir.resolve()}"
    if (params_dir / "manifest.ocdbt").is_file():
        return {"driver": "ocdbt", "base": base, "path": name}
    return {"driver": "file", "path": str(params_dir.resolve() / name)}


def _driver(params_dir: Path, name: str) -> str:
    """zarr (v2, .zarray) or zarr3 (zarr.json): orbax wrote either, depending on its version and options."""
    import tensorstore as ts

    store = ts.KvStore.open(_kvstore(params_dir, name)).result()
    return "zarr3" if store.read("/zarr.json").result().state == "value" else "zarr"


def read_params(params_dir: str | Path) -> Iterator[tuple[LeafPath, np.ndarray]]:
    """(leaf path, array) for every leaf of an orbax params directory, one at a time, in stored dtype."""
    import tensorstore as ts

    params_dir = Path(params_dir)
    for path in _leaf_paths(params_dir):
        name = ".".join(path)
        spec = {"driver": _driver(params_dir, name), "kvstore": _kvstore(params_dir, name)}
        array = ts.open(spec, open=True, read=True).result().read().result()
        yield strip_path(path), np.asarray(array)


def read_shapes(params_dir: str | Path) -> dict[LeafPath, tuple[int, ...]]:
    """Leaf path -> shape, from each array's metadata only (no data is read)."""
    import tensorstore as ts

    params_dir = Path(params_dir)
    shapes = {}
    for path in _leaf_paths(params_dir):
        name = ".".join(path)
        spec = {"driver": _driver(params_dir, name), "kvstore": _kvstore(params_dir, name)}
        shapes[strip_path(path)] = tuple(ts.open(spec, open=True).result().shape)
    return shapes


def strip_path(path: tuple[str, ...]) -> LeafPath:
    """("params", *path, "value") -> path; paths already without them are returned as they are."""
    if path and path[0] == "params":
        path = path[1:]
    if path and path[-1] == "value":
        path = path[:-1]
    return path


def leaf_table_shapes(doc: Mapping[str, Any]) -> dict[LeafPath, tuple[int, ...]]:
    """Shapes from a leaf table {"leaves": [{"path": [...], "shape": [...]}, ...]} (from jax.eval_shape)."""
    return {strip_path(tuple(leaf["path"])): tuple(leaf["shape"]) for leaf in doc["leaves"]}


# --------------------------------------------------------------------------------------------------
# The architecture, from the leaves' shapes
# --------------------------------------------------------------------------------------------------


def _shape(shapes: Mapping[LeafPath, tuple[int, ...]], *path: str) -> tuple[int, ...]:
    if path not in shapes:
        raise ValueError(f"reference checkpoint: missing leaf {'/'.join(path)} (needed to infer the architecture)")
    return shapes[path]


def infer_config(shapes: Mapping[LeafPath, tuple[int, ...]], *, action_horizon: int, **fields: Any) -> ModelConfig:
    """The ModelConfig of a pi0.5-style LAP tree; `preset: lap-3b` when the architecture is LAP-3B's.

    action_horizon (not stored in the weights) and any other ModelConfig field come from the caller."""
    if (*_LLM, "layers", "attn", "qkv_einsum", "w") in shapes:
        raise ValueError("reference checkpoint: fused qkv_einsum (num_kv_heads == num_heads) is not supported")
    if ("state_proj", "kernel") in shapes or ("time_mlp_in", "kernel") not in shapes:
        raise ValueError("reference checkpoint: not a pi0.5 tree (no time_mlp_in / adaRMS): pi0-style is unsupported")
    vocab, width = _shape(shapes, *_LLM, "embedder", "input_embedding")
    depth, heads, _, head_dim = _shape(shapes, *_LLM, "layers", "attn", "q_einsum", "w")
    kv_heads = _shape(shapes, *_LLM, "layers", "attn", "kv_einsum", "w")[2]
    mlp = _shape(shapes, *_LLM, "layers", "mlp", "gating_einsum")[-1]
    expert_width = _shape(shapes, *_LLM, "layers", "attn", "q_einsum_1", "w")[2]
    expert_mlp = _shape(shapes, *_LLM, "layers", "mlp_1", "gating_einsum")[-1]
    patch, _, _, vision_width = _shape(shapes, *_IMG, "embedding", "kernel")
    grid = math.isqrt(_shape(shapes, *_IMG, "pos_embedding")[1])
    attn = {"num_heads": heads, "num_kv_heads": kv_heads, "head_dim": head_dim}
    data = {
        "family": "gemma",
        "vocab_size": vocab,
        "vlm": DecoderConfig(width=width, depth=depth, mlp_dim=mlp, **attn),
        "expert": DecoderConfig(width=expert_width, depth=depth, mlp_dim=expert_mlp, **attn),
        "vision": VisionConfig(
            image_size=grid * patch,
            patch_size=patch,
            width=vision_width,
            depth=_shape(shapes, *_ENC, "LayerNorm_0", "scale")[0],
            mlp_dim=_shape(shapes, *_ENC, "MlpBlock_0", "Dense_0", "kernel")[-1],
            num_heads=_shape(shapes, *_ENC, "MultiHeadDotProductAttention_0", "query", "kernel")[2],
        ),
        "action_dim": _shape(shapes, "action_in_proj", "kernel")[0],
        "action_horizon": action_horizon,
        **fields,
    }
    cfg = ModelConfig.model_validate(data)
    from lap.model.config import get_preset

    lap_3b = get_preset("lap-3b")
    architecture = ("family", "vocab_size", "vlm", "expert", "vision", "action_dim")
    if all(getattr(cfg, k) == getattr(lap_3b, k) for k in architecture):
        return ModelConfig.model_validate({**data, "preset": "lap-3b"})
    return cfg


# --------------------------------------------------------------------------------------------------
# The leaf -> parameter map
# --------------------------------------------------------------------------------------------------


def _dense(t: Tensor) -> Tensor:
    return t.T


def _q(t: Tensor) -> Tensor:  # [N, D, H] -> [N H, D]
    return t.permute(0, 2, 1).reshape(-1, t.shape[1])


def _kv(which: int) -> Transform:  # [2, K, D, H] -> [K H, D]
    return lambda t: _q(t[which])


def _attn_out(t: Tensor) -> Tensor:  # [N, H, D] -> [D, N H]
    return t.reshape(-1, t.shape[-1]).T


def _heads_in(t: Tensor) -> Tensor:  # flax MHA [W, heads, hd] -> [heads hd, W]
    return t.reshape(t.shape[0], -1).T


def _heads_bias(t: Tensor) -> Tensor:  # [heads, hd] -> [heads hd]
    return t.reshape(-1)


def _heads_out(t: Tensor) -> Tensor:  # [heads, hd, W] -> [W, heads hd]
    return t.reshape(-1, t.shape[-1]).T


def _same(t: Tensor) -> Tensor:
    return t


def _layer(i: int, fn: Transform) -> Transform:
    return lambda t: fn(t[i])


def _decoder_leaves(suffix: str, stream: str) -> list[tuple[LeafPath, str, Transform]]:
    """One stream's stacked leaves: (leaf path under llm/layers, our name under layers.{i}.{stream}, transform)."""
    ada = suffix == "_1"  # the expert: adaRMS norms (a Dense giving scale, shift and gate)
    leaves = [
        (("attn", f"q_einsum{suffix}", "w"), "q_proj.weight", _q),
        (("attn", f"kv_einsum{suffix}", "w"), "k_proj.weight", _kv(0)),
        (("attn", f"kv_einsum{suffix}", "w"), "v_proj.weight", _kv(1)),
        (("attn", f"attn_vec_einsum{suffix}", "w"), "o_proj.weight", _attn_out),
        ((f"mlp{suffix}", "gating_einsum"), "mlp.gate_proj.weight", lambda t: t[0].T),
        ((f"mlp{suffix}", "gating_einsum"), "mlp.up_proj.weight", lambda t: t[1].T),
        ((f"mlp{suffix}", "linear"), "mlp.down_proj.weight", _dense),
    ]
    for leaf_norm, ours in (("pre_attention_norm", "attn_norm"), ("pre_ffw_norm", "mlp_norm")):
        if ada:
            dense = (f"{leaf_norm}{suffix}", "Dense_0")
            leaves += [((*dense, "kernel"), f"{ours}.modulation.weight", _dense)]
            leaves += [((*dense, "bias"), f"{ours}.modulation.bias", _same)]
        else:
            leaves.append(((leaf_norm, "scale"), f"{ours}.weight", _same))
    return [(leaf, f"{stream}.{name}", fn) for leaf, name, fn in leaves]


_VISION_BLOCK = (
    (("LayerNorm_0", "scale"), "norm1.weight", _same),
    (("LayerNorm_0", "bias"), "norm1.bias", _same),
    (("LayerNorm_1", "scale"), "norm2.weight", _same),
    (("LayerNorm_1", "bias"), "norm2.bias", _same),
    *(
        ((("MultiHeadDotProductAttention_0", src, "kernel"), f"{dst}.weight", _heads_in))
        for src, dst in (("query", "q_proj"), ("key", "k_proj"), ("value", "v_proj"))
    ),
    *(
        ((("MultiHeadDotProductAttention_0", src, "bias"), f"{dst}.bias", _heads_bias))
        for src, dst in (("query", "q_proj"), ("key", "k_proj"), ("value", "v_proj"))
    ),
    (("MultiHeadDotProductAttention_0", "out", "kernel"), "o_proj.weight", _heads_out),
    (("MultiHeadDotProductAttention_0", "out", "bias"), "o_proj.bias", _same),
    (("MlpBlock_0", "Dense_0", "kernel"), "fc1.weight", _dense),
    (("MlpBlock_0", "Dense_0", "bias"), "fc1.bias", _same),
    (("MlpBlock_0", "Dense_1", "kernel"), "fc2.weight", _dense),
    (("MlpBlock_0", "Dense_1", "bias"), "fc2.bias", _same),
)


def leaf_map(cfg: ModelConfig) -> dict[LeafPath, list[tuple[str, Transform]]]:
    """Leaf path -> [(our parameter name, leaf -> tensor)]: every parameter of LapModel(cfg) exactly once."""
    out: dict[LeafPath, list[tuple[str, Transform]]] = {}

    def add(leaf: LeafPath, name: str, fn: Transform) -> None:
        out.setdefault(leaf, []).append((name, fn))

    add((*_IMG, "embedding", "kernel"), "vision.patch_embed.weight", lambda t: t.permute(3, 2, 0, 1))
    add((*_IMG, "embedding", "bias"), "vision.patch_embed.bias", _same)
    add((*_IMG, "pos_embedding"), "vision.pos_embed", lambda t: t[0])
    add((*_IMG, "Transformer", "encoder_norm", "scale"), "vision.final_norm.weight", _same)
    add((*_IMG, "Transformer", "encoder_norm", "bias"), "vision.final_norm.bias", _same)
    add((*_IMG, "head", "kernel"), "projector.linear.weight", _dense)
    add((*_IMG, "head", "bias"), "projector.linear.bias", _same)
    for i in range(cfg.vision.depth):
        for leaf, name, fn in _VISION_BLOCK:
            add((*_ENC, *leaf), f"vision.blocks.{i}.{name}", _layer(i, fn))
    add((*_LLM, "embedder", "input_embedding"), "embed.weight", _same)
    add((*_LLM, "final_norm", "scale"), "vlm_norm.weight", _same)
    streams = [("", "vlm")]
    if cfg.has_expert:
        streams.append(("_1", "expert"))
        add((*_LLM, "final_norm_1", "Dense_0", "kernel"), "expert_norm.modulation.weight", _dense)
        add((*_LLM, "final_norm_1", "Dense_0", "bias"), "expert_norm.modulation.bias", _same)
        for src, dst in (("action_in_proj", "action_in"), ("action_out_proj", "action_out"),
                         ("time_mlp_in", "time_in"), ("time_mlp_out", "time_out")):  # fmt: skip
            add((src, "kernel"), f"action_head.{dst}.weight", _dense)
            add((src, "bias"), f"action_head.{dst}.bias", _same)
    for suffix, stream in streams:
        for leaf, name, fn in _decoder_leaves(suffix, stream):
            for i in range(cfg.vlm.depth):
                add((*_LLM, "layers", *leaf), f"layers.{i}.{name}", _layer(i, fn))
    return out


def convert_leaves(
    leaves: Mapping[LeafPath, Tensor], cfg: ModelConfig, expected: Mapping[str, torch.Size | tuple[int, ...]]
) -> dict[str, Tensor]:
    """Our state dict from the reference leaves (float32 tensors, or meta tensors for a shape check).

    `expected` is {name: shape} of LapModel(cfg). Raises ValueError listing unmapped leaves, missing
    leaves, unfilled parameters and shape mismatches together."""
    plan = leaf_map(cfg)
    unmapped = sorted("/".join(p) for p in leaves if p not in plan)
    missing = sorted("/".join(p) for p in plan if p not in leaves)
    state, mismatched = {}, []
    for path, targets in plan.items():
        if path not in leaves:
            continue
        for name, fn in targets:
            try:
                tensor = fn(leaves[path])
            except (IndexError, RuntimeError) as exc:
                mismatched.append(f"{'/'.join(path)} {tuple(leaves[path].shape)} -> {name}: {exc}")
                continue
            want = tuple(expected.get(name, ()))
            if tuple(tensor.shape) != want:
                mismatched.append(f"{'/'.join(path)} {tuple(leaves[path].shape)} -> {name} {tuple(tensor.shape)}, "
                                  f"model has {want}")  # fmt: skip
            state[name] = tensor.contiguous()
    explained = {name for path in plan if path not in leaves for name, _ in plan[path]}  # by a missing leaf
    unfilled = sorted(set(expected) - set(state) - explained)
    problems = {"unmapped leaves": unmapped, "missing leaves": missing, "shape mismatches": mismatched,
                "parameters no leaf maps to": unfilled}  # fmt: skip
    raise_if_bad("reference checkpoint does not map onto the model", problems, shown=40)
    return state


def to_tensor(array: np.ndarray) -> Tensor:
    """A stored array (float32, bfloat16 via ml_dtypes, float16) as a float32 tensor."""
    return torch.from_numpy(np.ascontiguousarray(np.asarray(array, dtype=np.float32)))
