"""`lap inspect DIR --suggest`: a standardization entry proposed from a dataset's features, as YAML to paste.

Each guess comes from the features' names, shapes and sampled values, and is printed with its evidence:
a unit-norm 4-column window is a quaternion (orthonormal 6 or 9 columns: rot6d, a matrix), the 3 columns
before it the position, a column that sits at two values most of the time a gripper (commanded when it is
in the action, measured when in the state), image and video features cameras (a name with wrist, hand or
gripper: the wrist camera), a state of joint names with a model file (--model) forward kinematics, names
of two arms (left_*, right_*) an arm to pick. What the data cannot tell (quaternion component order, the
base frame's axes, Euler vs axis-angle, the model file of a joint-only arm) is listed under DECIDE.
Finally the proposed entry is validated and tried on the sampled episodes; the result is printed too.
"""

from __future__ import annotations

import itertools
import logging
import re
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from lap.data.entry import NAME_PATTERN, DatasetEntry
from lap.data.readers import rlds
from lap.data.readers.guesses import (
    JOINT_NAME,
    Feature,
    Layout,
    Proposal,
    guess_alignment,
    guess_arm,
    guess_cameras,
    guess_grippers,
    guess_kinematics,
    guess_pose,
    guess_target,
)
from lap.data.readers.lerobot import LeRobotDataset
from lap.data.readers.lerobot_format import DEFAULT_FEATURES
from lap.data.readers.sources import detect_format, iter_raw, lerobot_roots
from lap.data.readers.standardize import standardize_episode

logger = logging.getLogger(__name__)

NUM_SAMPLED = 8
"""Episodes whose values the guesses are made from."""
_BOOKKEEPING = {*DEFAULT_FEATURES, "is_first", "is_last", "is_terminal", "reward", "discount"}
_FIELD_ORDER = (
    "format", "embodiment", "fps", "primary_image", "wrist_image", "other_images", "pose", "kinematics",
    "target_pose", "base_axes", "alignment", "gripper", "gripper_state", "instruction_keys", "arm",
)  # fmt: skip


# -- reading the dataset -------------------------------------------------------------------------------------


def _lerobot_layout(path: Path) -> tuple[dict[str, Any], list[str], list[str], dict[str, Any]]:
    roots = lerobot_roots(path)
    ds = LeRobotDataset(roots[0])
    cameras = [k for k, f in ds.features.items() if f["dtype"] in ("video", "image")]
    names = {k: f.get("names") for k, f in ds.features.items()}
    summary = (
        f"LeRobot {ds.version}, {sum(LeRobotDataset(r).num_episodes for r in roots)} episodes in {len(roots)} "
        f"dataset(s), {ds.fps} fps, robot_type {ds.robot_type}, {len(ds.tasks)} tasks"
    )
    info = {"fps": float(ds.fps), "robot_type": ds.robot_type, "summary": summary}
    return info, cameras, ["task"], names


def _rlds_layout(path: Path) -> tuple[dict[str, Any], list[str], list[str], dict[str, Any]]:
    info, leaves = rlds.load_builder(path)
    steps = [leaf for leaf in leaves if leaf.in_steps]
    cameras = [leaf.path for leaf in steps if leaf.kind == "image"]
    texts = [leaf.path for leaf in steps if leaf.kind == "text" and re.search(r"instruction|language", leaf.path)]
    summary = f"RLDS {info.get('name')} {info.get('version', '')}"
    return {"fps": None, "robot_type": None, "summary": summary}, cameras, texts, {}


def _names(value: Any, width: int) -> list[str] | None:
    if isinstance(value, dict) and len(value) == 1:
        value = next(iter(value.values()))
    return list(value) if isinstance(value, list) and len(value) == width else None


def read_layout(path: str | Path, split: str = "train") -> Layout:
    """The features of the dataset at `path` and the values of its first NUM_SAMPLED episodes."""
    path = Path(path)
    fmt = detect_format(path)
    raws = list(itertools.islice(iter_raw(path, fmt, split, with_images=False), NUM_SAMPLED))
    if not raws:
        raise ValueError(f"{path}: no episode in split {split!r} to propose an entry from")
    info, cameras, texts, names = _lerobot_layout(path) if fmt == "lerobot" else _rlds_layout(path)
    features = {}
    for key, value in raws[0].steps.items():
        value = np.asarray(value)
        if key in _BOOKKEEPING or key in cameras or value.dtype.kind not in "fiub" or value.ndim == 0:
            continue
        rows = [np.asarray(r.steps[key], dtype=np.float64).reshape(len(r), -1) for r in raws if len(r)]
        flat = np.concatenate(rows)
        features[key] = Feature(key, _names(names.get(key), flat.shape[1]), flat, np.stack([r[0] for r in rows]))
    return Layout(path=path, format=fmt, cameras=cameras, texts=texts, features=features, raws=raws, **info)


# -- the proposal -------------------------------------------------------------------------------------------


def _entry(name: str, p: Proposal) -> DatasetEntry:
    return DatasetEntry.model_validate({"name": name, **p.fields})


def _try(name: str, p: Proposal, layout: Layout) -> list[Any]:
    """Validate the entry and standardize the sampled episodes with it; the findings go to p.checks."""
    try:
        entry = _entry(name, p)
    except ValueError as exc:
        p.checks.append(f"the proposal does not validate yet: {exc}".replace("\n", " "))
        return []
    episodes, errors = [], []
    for raw in layout.raws:
        try:
            episodes.append(standardize_episode(entry, raw, with_images=False))
        except ValueError as exc:
            errors.append(str(exc))
    if errors:
        p.checks.append(f"{len(errors)} of {len(layout.raws)} sampled episodes do not standardize: {errors[0]}")
    return episodes


def suggest_entry(path: str | Path, *, name: str | None = None, model: str | Path | None = None) -> Proposal:
    """The proposed entry for the dataset at `path` (module docstring)."""
    layout = read_layout(path)
    p = Proposal()
    p.set("format", layout.format, "meta/info.json" if layout.format == "lerobot" else "dataset_info.json")
    embodiment = layout.robot_type or re.sub(r"[^A-Za-z0-9_]+", "_", layout.path.name).strip("_") or "my_robot"
    p.set("embodiment", embodiment, "info.json robot_type" if layout.robot_type else "the directory name (CHANGE)")
    if layout.fps is None:
        p.set("fps", 10.0, "RLDS stores no rate")
        p.decide.append("fps: RLDS stores no control rate: set the rate the episodes were recorded at")
    else:
        p.set("fps", None, f"the dataset's own, {layout.fps:g} fps (info.json)")
    arm = guess_arm(p, layout)
    guess_cameras(p, layout, arm)
    states = sorted((f for f in layout.features.values() if not f.is_action), key=lambda f: "state" not in f.key)
    pose_columns: dict[str, set[int]] = {}
    if guess_pose(p, layout, states):
        spec = p.fields["pose"]
        pose_columns[spec["key"]] = set(range(*spec["pos"]))
        pose_columns.setdefault(spec.get("rot_key", spec["key"]), set()).update(range(*spec["rot"]))
    elif states:
        joints = max(states, key=lambda f: sum(bool(f.names and JOINT_NAME.search(f.name(c))) for c in range(f.width)))
        pose_columns[joints.key] = guess_kinematics(p, layout, joints, arm, Path(model) if model else None)
        if model is not None:
            _propose_tcp(p, Path(model))
    else:
        p.decide.append("pose: no numeric observation feature; point pose (or kinematics) at the end-effector pose")
    guess_grippers(p, layout, arm, pose_columns)
    texts = layout.texts or ["CHANGE_ME"]
    p.set(
        "instruction_keys",
        texts,
        "LeRobot's task of each episode"
        if layout.format == "lerobot"
        else ("text features named instruction/language" if layout.texts else "no text feature found"),
    )
    p.decide.append(
        "base_axes: the base frame is taken to be +x forward, +y left, +z up; if the robot's is not, set "
        "base_axes (a known motion must read right in the language-actions of lap inspect --entry)"
    )
    guess_target(p, layout)
    entry_name = name or _entry_name(layout.path)
    episodes = _try(entry_name, p, layout)
    if episodes:
        guess_alignment(p, episodes)
        episodes = _try(entry_name, p, layout)
        _check_travel(p, episodes, len(layout.raws))
    p.fields = {"name": entry_name, **p.fields}
    return p


MAX_MEAN_SPEED_M_S = 1.5
"""Mean end-effector speed over an episode above which the proposal warns: tabletop arms move a few to a few
tens of cm per second (docs/your-data.md, step 5); metres per second mean a unit or column error."""


def _check_travel(p: Proposal, episodes: list[Any], num_sampled: int) -> None:
    """The end effector's path length per episode, with a warning when the mean speed is not an arm's."""
    travel = [float(np.linalg.norm(np.diff(ep.ee_pos, axis=0), axis=1).sum()) for ep in episodes]
    seconds = [len(ep) / ep.fps for ep in episodes]
    p.checks.append(
        f"{len(episodes)} of {num_sampled} sampled episodes standardize; the end effector travels "
        f"{100 * min(travel):.0f}-{100 * max(travel):.0f} cm per episode"
    )
    speed = [t / max(s, 1e-9) for t, s in zip(travel, seconds, strict=True)]
    fast = [i for i, v in enumerate(speed) if v > MAX_MEAN_SPEED_M_S]
    if fast:
        i = max(fast, key=lambda k: speed[k])
        warning = (
            f"WARNING: the end effector moves {travel[i]:.1f} m in {seconds[i]:.1f} s ({speed[i]:.1f} m/s on average) "
            f"in {len(fast)} of {len(episodes)} sampled episodes, more than {MAX_MEAN_SPEED_M_S} m/s: a unit or "
            "column error (kinematics.unit deg/rad, kinematics.columns or joints, pose.pos_unit, pose.pos, the fps); "
            "fix it before training"
        )
        p.checks.append(warning)
        p.decide.append(warning.removeprefix("WARNING: "))
        logger.warning("suggest: %s", warning)


def _propose_tcp(p: Proposal, model: Path) -> None:
    """Move an end-effector body the guess named to the tool centre point of the model (a site or the centre
    of the fingertips), and say so; left as it is when the model has neither."""
    from lap.data.readers.kinematics import load_model, propose_tcp

    spec = p.fields["kinematics"]
    if "ee_body" not in spec or spec.get("tcp_offset"):
        return
    tcp = propose_tcp(load_model(model), spec["ee_body"], str(model))
    if tcp is None:
        return
    body = spec["ee_body"]
    if tcp.ee_site is not None:
        del spec["ee_body"]
        spec["ee_site"] = tcp.ee_site
    else:
        spec["tcp_offset"] = list(tcp.tcp_offset)
    p.why["kinematics"] += f"; tool centre point: {tcp.evidence}"
    p.decide[:] = [
        f"kinematics: the tool centre point is proposed from the model ({tcp.evidence}) instead of the body "
        f"{body!r}; CHECK that it is the point the gripper closes at"
        if item.startswith(f"kinematics.ee_body: {body} is a guess")
        else item
        for item in p.decide
    ]


def _entry_name(path: Path) -> str:
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", path.resolve().name).strip("_.-") or "my_dataset"
    return name if re.match(NAME_PATTERN, name) else f"d_{name}"


def _flow(value: Any) -> str:
    text = yaml.safe_dump(value, default_flow_style=True, width=10**6, sort_keys=False).strip()
    return text.removesuffix("...").strip()


def render(p: Proposal, path: str | Path) -> str:
    """The proposal as YAML: the entry under its name, evidence as comments, then what to decide and check."""
    fields = dict(p.fields)
    name = fields.pop("name")
    lines = [
        f"# Proposed standardization entry for {path}",
        "# Paste it under `data: entries:` in params.yaml; each comment is the evidence of its guess.",
        f"{name}:",
    ]
    for key in sorted(fields, key=_FIELD_ORDER.index):
        value, why = fields[key], p.why.get(key, "")
        if isinstance(value, dict):
            lines.append(f"  {key}:{'  # ' + why if why else ''}")
            lines.extend(f"    {k}: {_flow(v)}" for k, v in value.items())
        else:
            lines.append(f"  {key}: {_flow(value)}{'  # ' + why if why else ''}")
    lines.append("# DECIDE (the data cannot tell):")
    lines.extend(f"#   - {item}" for item in p.decide)
    lines.append("# CHECKED on the sampled episodes:")
    lines.extend(f"#   - {item}" for item in p.checks)
    lines += [
        "# Then read it through a mixture (data: mixtures:), e.g.",
        f"#   {name}: [{{name: {name}, path: {path}, entry: {name}}}]",
        f"# and look at its language-actions: lap inspect {path} --entry {name} --params params.yaml",
    ]
    return "\n".join(lines) + "\n"


# -- --write: the entry and a mixture that reads it, into params.yaml ----------------------------------------


def _top_section(lines: list[str], name: str, path: str) -> tuple[int, int]:
    """[start, stop) of the lines of a top-level section (its key line included)."""
    start = next((i for i, line in enumerate(lines) if re.match(rf"{name}:\s*(#.*)?$", line)), None)
    if start is None:
        raise ValueError(f"{path}: no top-level `{name}:` section to write into")
    stop = next((i for i in range(start + 1, len(lines)) if re.match(r"[^\s#]", lines[i])), len(lines))
    while stop > start + 1 and not lines[stop - 1].strip():
        stop -= 1
    return start, stop


def _insert_under(lines: list[str], key: str, block: list[str], start: int, stop: int, path: str) -> None:
    """Put `block` first under `  key:` of the section lines[start:stop] (made a block mapping when it is `{}`),
    or add the key at the section's end."""
    for i in range(start + 1, stop):
        found = re.match(rf"  {key}:(\s*)(\{{\s*\}})?(\s*#.*)?$", lines[i].rstrip("\n"))
        if found:
            if found.group(2):  # `entries: {}   # comment` -> `entries:   # comment`
                lines[i] = f"  {key}:{found.group(1)}{' ' * len(found.group(2))}{found.group(3) or ''}"
                lines[i] = lines[i].rstrip() + "\n"
            lines[i + 1 : i + 1] = block
            return
        if re.match(rf"  {key}:", lines[i]):
            raise ValueError(f"{path}: data.{key} is written in flow style ({lines[i].strip()}); add the entry by hand")
    lines[stop:stop] = [f"  {key}:\n", *block]


def params_with_proposal(text: str, p: Proposal, dataset_dir: str | Path, path: str = "params.yaml") -> str:
    """params.yaml's text with the proposed entry under data.entries and a mixture of the same name that reads
    `dataset_dir` with it under data.mixtures; every other line is kept as it is (comments included), and the
    result is checked to parse to the old document plus those two keys."""
    fields = dict(p.fields)
    name = fields.pop("name")
    old = yaml.safe_load(text) or {}
    data = old.get("data") or {}
    for key in ("entries", "mixtures"):
        if name in (data.get(key) or {}):
            raise ValueError(f"{path}: data.{key}.{name} exists already: remove it, or pass another --name")
    entry_lines = [f"    {name}:  # lap inspect {dataset_dir} --suggest: check what it listed under DECIDE\n"]
    for key in sorted(fields, key=_FIELD_ORDER.index):
        value = fields[key]
        if isinstance(value, dict):
            entry_lines.append(f"      {key}:\n")
            entry_lines.extend(f"        {k}: {_flow(v)}\n" for k, v in value.items())
        else:
            entry_lines.append(f"      {key}: {_flow(value)}\n")
    source = {"name": name, "path": str(dataset_dir), "entry": name}
    mixture_lines = [f"    {name}:  # fine-tuning: finetune.mixture={name}\n", f"      - {_flow(source)}\n"]
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines[-1] += "\n"
    start, stop = _top_section(lines, "data", path)
    _insert_under(lines, "entries", entry_lines, start, stop, path)
    start, stop = _top_section(lines, "data", path)
    _insert_under(lines, "mixtures", mixture_lines, start, stop, path)
    new_text = "".join(lines)
    new = yaml.safe_load(new_text)
    expected = {**old, "data": {**data}}
    expected["data"]["entries"] = {**(data.get("entries") or {}), name: yaml.safe_load(yaml.safe_dump(fields))}
    expected["data"]["mixtures"] = {**(data.get("mixtures") or {}), name: [source]}
    if new != expected:
        raise ValueError(f"{path}: the text edit would not give the expected document; add the entry by hand")
    return new_text
