"""Prompt format, state tokens and motion-prediction questions."""

from __future__ import annotations

import numpy as np
import pytest

from lap.language_action import prompt as pr


def test_reference_prompt_example():
    state = np.array([131, 92, 180, 127, 255, 128, 0, 128, 127, 255]) / 128.0 - 1.0 + 1e-3  # inside each bin
    tokens = pr.state_tokens(state)
    assert tokens == "131 92 180 127 255 128 0 128 127 255"
    assert pr.build_prompt("pick up the cup", "end_effector", tokens) == (
        "Task: pick up the cup, predict the robot's action in the end-effector frame; "
        "State: 131 92 180 127 255 128 0 128 127 255; Answer: "
    )
    assert pr.build_prompt("pick up the cup", "base", "1 2").startswith(
        "Task: pick up the cup, predict the robot's action in the robot base frame; State: 1 2;"
    )


def test_instruction_cleaning():
    assert pr.clean_instruction("  Put_the block\nin the Bowl. ") == "Put the block in the Bowl"
    assert pr.clean_instruction("open the drawer") == "open the drawer"
    assert pr.clean_instruction("stop..") == "stop."  # only one trailing period is removed


def test_state_tokens_bins_and_clipping():
    edges = np.linspace(-1, 1, 257)[:-1]
    x = np.array([-1.0, -0.99, -1 / 128, -1e-9, 0.0, 0.5, 0.999, 1.0, -1.5, 2.0])
    expected = np.clip(np.digitize(np.clip(x, -1, 1), edges) - 1, 0, 255)
    assert pr.state_tokens(x) == " ".join(map(str, expected))
    assert pr.state_tokens(x).split() == ["0", "1", "127", "127", "128", "192", "255", "255", "0", "255"]
    assert pr.state_tokens(np.zeros((2, 10)), bins=2) == ["1 1 1 1 1 1 1 1 1 1"] * 2
    with pytest.raises(ValueError, match=r"state\[3\]: expected a finite number"):
        pr.state_tokens(np.array([0, 0, 0, np.nan]))


def test_vqa_questions_and_prompts():
    rng = np.random.default_rng(0)
    questions = {pr.vqa_question(rng, "end_effector") for _ in range(200)}
    assert len(questions) == 10
    assert all("end-effector frame" in q for q in questions)
    assert all("robot base frame" in pr.vqa_question(rng, "base") for _ in range(20))
    assert pr.vqa_question(np.random.default_rng(3), "base") == pr.vqa_question(np.random.default_rng(3), "base")
    assert pr.build_vqa_prompt("What is on the table?") == "Task: What is on the table?; Answer: "
    assert pr.build_vqa_prompt("Describe the motion", "1 2 3") == "Task: Describe the motion; State: 1 2 3; Answer: "
    assert pr.prediction_offset_steps(15) == 37 and pr.prediction_offset_steps(0.2) == 1


def test_bad_frame():
    with pytest.raises(ValueError, match="frame"):
        pr.build_prompt("x", "wrist", "1")
    with pytest.raises(ValueError, match="frame"):
        pr.vqa_question(np.random.default_rng(0), "camera")


def test_prompt_without_state():
    with_state = pr.build_prompt("pick up the cup", "base", "1 2 3")
    without = pr.build_prompt("pick up the cup", "base", None)
    assert without == "Task: pick up the cup, predict the robot's action in the robot base frame; Answer: "
    assert pr.drop_state(with_state) == without and pr.drop_state(without) == without
    vqa = pr.build_vqa_prompt("where does the arm go", "1 2")
    assert pr.drop_state(vqa) == "Task: where does the arm go; Answer: "  # the same clause in a VQA prompt
