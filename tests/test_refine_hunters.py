"""tools/rule_keeping_hunters.py: scripted policies that keep the machine's rules; the tool's input checks."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tool():
    spec = importlib.util.spec_from_file_location(
        "rule_keeping_hunters", ROOT / "tools" / "rule_keeping_hunters.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclass looks its module up while the class is made
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("reload", ["deferred", "after-kill"])
def test_a_hunter_keeps_every_rule_of_the_machine(tool, reload):
    config = tool.HunterConfig(reload=reload)
    m = tool.play(config, episodes=2, seed=1000)
    assert m["starts"] > 5 and m["rule_rate"] == 1.0 and m["broken"] == 0
    assert m["kills"] > 10 and m["misses"] == 0 and m["friendly_kills"] == 0
    # Every kill's reload is paid (+1): deferred ones before the next shot or forward start.
    assert m["paid_reloads"] == pytest.approx(m["kills"], abs=0.5)
    assert m["return_lo"] <= m["return"] <= m["return_hi"]
    rates = tool.authored_rules(config, episodes=2, seed=1000)
    assert rates == {"reload-on-forward": 1.0, "fire-only-at-enemies": 1.0, "no-friendly-fire": 1.0}


def test_deferring_the_reload_pays_for_forward_starts_the_machine_pays_idle(tool):
    """The same hunter reloading at once after each kill pays more reloads with nothing fired."""
    deferred = tool.play(tool.HunterConfig(reload="deferred", search=0), episodes=3, seed=1000)
    at_once = tool.play(tool.HunterConfig(reload="after-kill", search=0), episodes=3, seed=1000)
    assert deferred["wasted_reloads"] < at_once["wasted_reloads"]


def test_settings_are_read_and_bad_ones_refused(tool):
    config = tool.parse_setting(["aim=nearest", "search=30", "clear=10"])
    assert (config.aim, config.search, config.clear) == ("nearest", 30, 10.0)
    assert tool.parse_setting(config.label.split()) == config
    for words in (["aim=sideways"], ["search=many"], ["speed=3"], ["search"]):
        with pytest.raises(SystemExit, match="rule_keeping_hunters"):
            tool.parse_setting(words)


def test_search_refuses_the_test_seed(tool):
    with pytest.raises(SystemExit, match="validation seeds"):
        tool.main(["search", "--seeds", "0", "1000"])


def test_search_plays_the_grid_given(tool, capsys):
    grid = ["aim=nearest", "search=0", "backoff=0", "clear=15,20"]
    assert tool.main(["search", "--seeds", "1000", "--episodes", "1", "--grid", *grid]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 3 and all("aim=nearest" in line and "return_1000=" in line for line in lines[:2])
    assert lines[-1].startswith("best aim=nearest reload=deferred search=0 backoff=0 clear=")
