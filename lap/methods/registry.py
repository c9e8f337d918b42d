"""The registry of methods: every consumer asks here, by name, what a method is (lap.methods.method.Method).

Adding a method: write lap/methods/<name>.py declaring `METHOD = Method(...)` and add it to `_BUILTIN` below
(static imports, so the stages' dependency closures see every method module). Tests may `register` a method
of their own.
"""

from __future__ import annotations

from pathlib import Path

from lap.language_action.config import LanguageActionConfig
from lap.language_action.targets import TargetFormat
from lap.methods import lap, lap_cotrain, pi0, pi05_fast, vla0
from lap.methods.method import Method, TargetInputs
from lap.types import ACTION_DIM

_BUILTIN = (lap.METHOD, pi05_fast.METHOD, pi0.METHOD, vla0.METHOD, lap_cotrain.METHOD)
_METHODS: dict[str, Method] = {m.name: m for m in _BUILTIN}

DEFAULT = lap.METHOD.name
"""model.variant's default."""
COMPARED = (lap.METHOD.name, pi05_fast.METHOD.name, pi0.METHOD.name, vla0.METHOD.name)
"""LAP and the three replicated baselines: what the pretrain and evaluate stages train and compare by default."""


def names() -> tuple[str, ...]:
    """The registered methods, built-in ones first."""
    return tuple(_METHODS)


def get(name: str) -> Method:
    """The method called `name`; ValueError naming the known methods otherwise."""
    method = _METHODS.get(name)
    if method is None:
        raise ValueError(f"method: expected one of {', '.join(_METHODS)}, got {name!r}")
    return method


def check_name(name: str) -> str:
    """`name` if a method is registered under it (ModelConfig.variant's validator)."""
    return get(name).name


def register(method: Method) -> Method:
    """Add a method (tests; a new built-in method goes into `_BUILTIN`). ValueError when the name is taken."""
    if method.name in _METHODS:
        raise ValueError(f"method {method.name!r} is already registered")
    _METHODS[method.name] = method
    return method


def unregister(name: str) -> None:
    """Remove a method registered with `register` (built-in ones stay)."""
    if any(m.name == name for m in _BUILTIN):
        raise ValueError(f"method {name!r} is built in")
    get(name)
    del _METHODS[name]


def make_target_format(
    name: str,
    *,
    shards_dir: str | Path | None = None,
    lang: LanguageActionConfig | None = None,
    horizon: int = 10,
    dim: int = ACTION_DIM,
    fast: TargetFormat | None = None,
) -> TargetFormat:
    """The VLM target format of method `name` (TargetInputs documents the arguments)."""
    inputs = TargetInputs(shards_dir=shards_dir, lang=lang, horizon=horizon, dim=dim, fast=fast)
    return get(name).make_target(inputs)


def pretrain_overrides() -> dict[str, dict[str, object]]:
    """pretrain.model_overrides' default: each method's own model keys."""
    return {m.name: dict(m.pretrain_overrides) for m in _METHODS.values() if m.pretrain_overrides}


def reference_overrides() -> dict[str, dict[str, object]]:
    """Per method, the model keys language_action.convention reference requires (the reference's replicas)."""
    return {m.name: dict(m.reference_overrides) for m in _METHODS.values() if m.reference_overrides is not None}


def with_answer_text() -> tuple[str, ...]:
    """The methods whose VLM answer is a language-action text (serve.decode_text)."""
    return tuple(m.name for m in _METHODS.values() if m.decodes_language_action)
