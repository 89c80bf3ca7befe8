"""``--help`` of train / evaluate / visualize: each option states its default at most once (never
"(default: None)"), no reStructuredText backticks, ``--set`` / ``--scene-set`` list their fields."""
from __future__ import annotations

import dataclasses

import pytest

from livip3d import evaluate, train, visualize
from livip3d.data.scenes import SceneConfig
from livip3d.models import ModelConfig


@pytest.mark.parametrize("module", [train, evaluate, visualize], ids=lambda m: m.__name__)
def test_help_is_consistent(module, monkeypatch):
    monkeypatch.setenv("COLUMNS", "80")
    parser = module.build_parser()
    text = parser.format_help()
    assert "``" not in text and "(default: None)" not in text and "(default: False)" not in text
    formatter = parser._get_formatter()
    for action in parser._actions:
        help_text = formatter._expand_help(action) if action.help else ""
        assert help_text.lower().count("(default") <= 1, (action.option_strings, help_text)
        assert "SPEC" not in help_text, action.option_strings
    helps = {action.dest: formatter._expand_help(action) for action in parser._actions if action.help}
    if module is not visualize:
        for dest, config in (("scene_set", SceneConfig), ("model_set", ModelConfig)):
            listed = helps[dest].split("fields: " if module is train or dest == "scene_set" else "any of ", 1)[1]
            assert [name.strip() for name in listed.split(",")] == [f.name for f in dataclasses.fields(config)]
