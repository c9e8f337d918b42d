"""The model prompt, the discretized state tokens and the motion-prediction (VQA) questions.

Formats (reference section 3):
- robot sample:  "Task: {instruction}, predict the robot's action in the {frame phrase}; State: {tokens}; Answer: "
  (without "State: {tokens}; " when language_action.prompt_state is false)
- VQA sample:    "Task: {question}; Answer: "
- motion-prediction VQA (two frames 2.5 s apart): "Task: {question}; State: {tokens}; Answer: "
State tokens: the normalized 10-D state, each value cut into `bins` equal bins over [-1, 1]
(edges linspace(-1, 1, bins + 1)[:-1], bin = digitize - 1), printed as integers separated by spaces.
"""

from __future__ import annotations

import re

import numpy as np

from lap.language_action.geometry import validate_finite
from lap.language_action.motion import check_frame

FRAME_PHRASES = {"base": "robot base frame", "end_effector": "end-effector frame"}
"""How each frame is named in the prompt (and in the motion-prediction questions)."""

PREDICTION_SECONDS = 2.5
"""The second image of a motion-prediction question is this many seconds after the first."""

_DELTA_MOTION_QUESTIONS = (
    "Describe the robot's motion between these two frames (in the {frame})",
    "What movement did the robot make from the first image to the second (in the {frame})?",
    "How did the end effector move between the two images, expressed in the {frame}?",
    "Describe the change in the robot's pose from image one to image two in the {frame}",
    "Which motion takes the robot from the first frame to the second one (in the {frame})?",
    "State the robot's movement between these two views, using the {frame}",
    "From the first picture to the second, how did the gripper move (in the {frame})?",
    "Give the robot's displacement and rotation between the two images in the {frame}",
    "Explain how the robot moved between the first and the second image (in the {frame})",
    "What action did the robot perform between these two frames, in the {frame}?",
)


def clean_instruction(instruction: str, convention: str = "exact") -> str:
    """Underscores and newlines become spaces, outer whitespace and one trailing period are dropped.

    convention "reference": the reference's `strip().replace("_", " ").replace("\\n", " ").rstrip(".")`, which
    drops every trailing period and keeps whitespace the replacements or the periods leave at the end."""
    if convention == "reference":
        return instruction.strip().replace("_", " ").replace("\n", " ").rstrip(".")
    text = instruction.replace("_", " ").replace("\r", " ").replace("\n", " ").strip()
    return text[:-1].rstrip() if text.endswith(".") else text


def state_tokens(state_norm: np.ndarray, bins: int = 256) -> str | list[str]:
    """Discretize a normalized state [D] (-> one string) or [N, D] (-> a list) into bin indices 0..bins-1.

    Values are clipped to [-1, 1] first: the reference's inference path does not clip, so a value
    below -1 becomes the token -1 there; here it is bin 0.
    """
    x = validate_finite(state_norm, name="state")
    if x.ndim not in (1, 2) or x.shape[-1] == 0:
        raise ValueError(f"state: expected shape [D] or [N, D], got {list(x.shape)}")
    if int(bins) != bins or bins < 2:
        raise ValueError(f"bins: expected an integer >= 2, got {bins!r}")
    edges = np.linspace(-1.0, 1.0, int(bins) + 1)[:-1]
    idx = np.digitize(np.clip(x, -1.0, 1.0), edges) - 1
    lines = [" ".join(map(str, row)) for row in np.atleast_2d(idx).tolist()]
    return lines[0] if x.ndim == 1 else lines


def build_prompt(instruction: str, frame: str, state_tokens: str | None, *, convention: str = "exact") -> str:
    """The robot-sample prompt; `frame` is "base" or "end_effector" (convention: clean_instruction's);
    state_tokens None leaves the state clause out (language_action.prompt_state: false)."""
    phrase = FRAME_PHRASES[check_frame(frame)]
    task = f"{clean_instruction(instruction, convention)}, predict the robot's action in the {phrase}"
    state = f"State: {state_tokens}; " if state_tokens is not None else ""
    return f"Task: {task}; {state}Answer: "


_STATE_CLAUSE = re.compile(r"; State: [0-9 ]*; Answer: $")


def drop_state(prompt: str) -> str:
    """A robot-sample prompt without its state clause (unchanged when it has none)."""
    return _STATE_CLAUSE.sub("; Answer: ", prompt)


def vqa_question(rng: np.random.Generator, frame: str) -> str:
    """A motion-prediction question drawn uniformly from the templates, naming `frame`."""
    template = _DELTA_MOTION_QUESTIONS[int(rng.integers(len(_DELTA_MOTION_QUESTIONS)))]
    return template.format(frame=FRAME_PHRASES[check_frame(frame)])


def build_vqa_prompt(question: str, state_tokens: str | None = None) -> str:
    """A VQA prompt: "Task: {question}; Answer: ", with the state when given (motion prediction)."""
    state = f"State: {state_tokens}; " if state_tokens is not None else ""
    return f"Task: {clean_instruction(question)}; {state}Answer: "


def prediction_offset_steps(fps: float, seconds: float = PREDICTION_SECONDS) -> int:
    """Steps between the two images of a motion-prediction question: int(seconds * fps), at least 1."""
    if not np.isfinite(fps) or fps <= 0:
        raise ValueError(f"fps: expected a positive number, got {fps!r}")
    return max(1, int(seconds * fps))
