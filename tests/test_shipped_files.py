"""What ships stays true: every behavior and arena file validates, the reference documents every field."""

from __future__ import annotations

from pathlib import Path

import pytest

from opfor.arena import PERCEPTS, ArenaConfig
from opfor.cli import main
from opfor.typedconfig import describe_fields

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    "path",
    sorted((ROOT / "behaviors").glob("*.yaml")) + sorted((ROOT / "arenas").glob("*.yaml")),
    ids=lambda p: p.name,
)
def test_shipped_file_validates(path, capsys):
    assert main(["validate", str(path)]) == 0, capsys.readouterr().err


def test_reference_documents_every_arena_field_and_percept():
    text = (ROOT / "docs" / "reference.md").read_text()
    for key, _, _, _ in describe_fields(ArenaConfig):
        assert f"`{key}`" in text, key
    for p in PERCEPTS:
        assert f"`{p.name}`" in text, p.name
