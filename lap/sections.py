"""The base of every configuration section (lap/config.py and the config modules of the packages it gathers):
frozen pydantic models that refuse unknown keys, the errors that name a key path, and dict merging.

A leaf module: it imports nothing from lap, so every package's configuration can build on it.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict


class Section(BaseModel):
    """Base for every config section: frozen, keyword-only, unknown keys rejected."""

    model_config = ConfigDict(frozen=True, extra="forbid", protected_namespaces=(), use_attribute_docstrings=True)
    # use_attribute_docstrings: each field's docstring is its description (`lap config dump` writes it as a comment)


class ConfigError(ValueError):
    """params.yaml (or an override) does not validate; the message names every bad key path."""


class FieldError(ValueError):
    """A cross-field check that knows which field is wrong: its error reads `<section>.<field>: <message>`
    rather than naming only the section (pydantic places a model validator's error at the model)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field  # dotted path relative to the model that raised


def deep_merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    """`base` with `update` applied; nested dicts are merged key by key (a copy: neither input changes)."""
    merged = dict(base)
    for key, value in update.items():
        nested = isinstance(value, dict) and isinstance(base.get(key), dict)
        merged[key] = deep_merge(base[key], value) if nested else value
    return merged


def deep_diff(full: dict[str, Any], base: dict[str, Any]) -> dict[str, Any]:
    """The keys of `full` that differ from `base`, nested sections kept (empty when equal) and `preset` left out."""
    diff = {}
    for key, value in full.items():
        nested = isinstance(value, dict) and isinstance(base.get(key), dict)
        if nested:  # kept even when empty, so `--set model.vlm.depth=4` finds its section
            diff[key] = deep_diff(value, base[key])
        elif key != "preset" and base.get(key) != value:
            diff[key] = value
    return diff
