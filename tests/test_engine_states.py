"""Run states are one enum: every view knows each of them, and they serialise as their plain words."""

from __future__ import annotations

import json

from pipeline.cli import STATE_STYLE
from pipeline.report import STATE_COLOURS
from pipeline.runner import StageState
from pipeline.states import DONE, PRODUCED, RunState


def test_every_state_has_a_style_and_a_colour():
    assert set(STATE_STYLE) == set(RunState) == set(STATE_COLOURS)


def test_states_serialise_as_their_words():
    text = json.dumps(StageState("summary", RunState.CHECK_FAILED).to_json())
    assert '"state": "check_failed"' in text
    assert "check_failed" in PRODUCED and "check_failed" not in DONE  # catalog rows hold plain strings
