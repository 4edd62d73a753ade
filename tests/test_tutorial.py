"""docs/tutorial.md's commands run as written, and the figures it quotes are what they print.

The cheap, deterministic steps (validate, run, record, dataset info) run at the tutorial's own
scale and their quoted numbers are checked exactly. The learning steps (clone,
refine, retention, inspect) run the very command lines of the tutorial at a reduced scale (fewer
epochs, rounds, decisions and episodes, a smaller network: the substitutions in ``REDUCED`` and
``REDUCED_EXTRA``), which checks that each
works as written and ends as the tutorial says; their figures at full scale are measured ones
(docs/results.md, "The tutorial's path").
"""

from __future__ import annotations

import os
import re
import shlex
from pathlib import Path

import pytest

from opfor.cli import main

ROOT = Path(__file__).resolve().parents[1]
TUTORIAL = (ROOT / "docs" / "tutorial.md").read_text()

# option -> the value it takes in the reduced run of a learning step
REDUCED = {
    "clone": {"--epochs": "1", "--dagger-episodes": "2", "--dagger-epochs": "1"},
    "refine": {"--steps": "1024", "--eval-every": "1024", "--eval-episodes": "1", "--final-episodes": "1"},
    "eval": {"--episodes": "2"},
    "retention": {"--episodes": "2"},
    "inspect": {},
}
REDUCED_EXTRA = {
    # a small network: the step is checked to run as written, not to learn
    "clone": ["--frames", "4", "--hidden", "32", "--head-hidden", "32", "--dagger-eval-episodes", "2"],
    "refine": ["--envs", "2", "--n-steps", "256", "--critic-warmup-steps", "0"],
}


def commands() -> list[list[str]]:
    """Every ``opfor`` command of the tutorial's ``sh`` blocks, in order, as argument lists."""
    out = []
    for block in re.findall(r"```sh\n(.*?)```", TUTORIAL, flags=re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("#", 1)[0].strip()
            if line.startswith("opfor "):
                out.append(shlex.split(line)[1:])
    return out


def quoted(pattern: str) -> str:
    """The one match of ``pattern``'s group in the tutorial (the test fails if the text changed)."""
    found = re.findall(pattern, TUTORIAL)
    assert len(found) == 1, (pattern, found)
    return found[0]


def reduced(args: list[str]) -> list[str]:
    """A learning step's arguments at the reduced scale."""
    subs = REDUCED[args[0]]
    out = list(args)
    for i, a in enumerate(out[:-1]):
        if a in subs:
            out[i + 1] = subs[a]
    return out + REDUCED_EXTRA.get(args[0], [])


@pytest.fixture
def workdir(tmp_path):
    """A directory laid out like the repository's root, where the tutorial's relative paths work."""
    for name in ("behaviors", "arenas"):
        (tmp_path / name).symlink_to(ROOT / name)
    cwd = os.getcwd()
    os.chdir(tmp_path)
    yield tmp_path
    os.chdir(cwd)


def run(args: list[str], capsys) -> tuple[int, str, str]:
    code = main(args)
    out, err = capsys.readouterr()
    return code, out, err


def test_the_authoring_steps_print_what_the_tutorial_quotes(workdir, capsys, tmp_path):
    sentry = re.search(r"Create `behaviors/my_sentry.yaml`:\n\n```yaml\n(.*?)```", TUTORIAL, flags=re.S)
    assert sentry, "the tutorial's sentry file"
    own = tmp_path / "own"
    own.mkdir()
    (own / "my_sentry.yaml").write_text(sentry.group(1))
    assert (ROOT / "behaviors" / "sentry_fsm.yaml").read_text().split("kind:", 1)[1] == sentry.group(1).split(
        "kind:", 1
    )[1], "the tutorial's sentry is the shipped behaviors/sentry_fsm.yaml"
    code, out, _ = run(["run", str(own / "my_sentry.yaml"), "--episodes", "10", "--seed", "0"], capsys)
    assert code == 0
    assert f"return: mean {quoted(r'The sentry scores ([0-9.]+) on average')}" in out
    code, out, _ = run(["run", "behaviors/killbox_fsm.yaml", "--episodes", "50", "--seed", "0"], capsys)
    assert f"return: mean {quoted(r'mean return of the machine over these 50 episodes is ([0-9.]+)')}" in out


@pytest.mark.slow
def test_the_pipeline_runs_as_written_and_its_recording_is_the_one_quoted(workdir, capsys):
    # The 1M-step recording is the tutorial's aside; its small one is what the steps after it use.
    cmds = [c for c in commands() if c[0] in ("record", "dataset", *REDUCED)]
    cmds = [c for c in cmds if c[0] != "record" or "--steps" in c]
    kinds = [c[0] for c in cmds]
    assert kinds.count("record") == 1 and {"clone", "refine", "retention", "inspect"} <= set(kinds), kinds
    line = quoted(r"\n(data/fsm-small: [^\n]*test episodes)\n")
    for args in cmds:
        if args[0] in ("record", "dataset"):
            code, out, err = run(args, capsys)
            assert code == 0, err
            if args[0] == "record":
                assert line in out + err
            continue
        code, out, err = run(reduced(args), capsys)
        # refine and retention exit 3 when a --retain rule fails: at this scale it may.
        assert code in ((0, 3) if args[0] in ("refine", "retention") else (0,)), (args, err)
        if args[0] == "clone":
            assert "test accuracy" in out
    assert (workdir / "reports" / "ppo" / "report.html").is_file()
    assert list(workdir.glob("*.rrd")), "the inspect step wrote its recording"


def _headline_tool():
    import importlib.util

    spec = importlib.util.spec_from_file_location("headline", ROOT / "tools" / "headline.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    return tool


HEADER = "| | mean return | lowest episode | reload-on-forward | fire-only-at-enemies | no-friendly-fire |"


def test_the_demos_table_is_quoted_alike_in_the_tutorial_readme_and_results():
    """make demo checks its table against the tutorial's (tools/headline.py --expect); the README and
    results.md quote the same measured figures."""
    tool = _headline_tool()
    tutorial = tool.quoted_rows(HEADER + "\n|---|", TUTORIAL)
    assert set(tutorial) >= {"machine (killbox)", "clone", "refined", "refined + shield"}, tutorial
    for doc in ("README.md", "docs/results.md"):
        assert tool.quoted_rows(HEADER + "\n|---|", (ROOT / doc).read_text()) == tutorial, doc
    makefile = (ROOT / "Makefile").read_text()
    assert "tools/headline.py" in makefile and "--expect docs/tutorial.md" in makefile


def test_the_headline_check_names_each_figure_that_differs(tmp_path):
    tool = _headline_tool()

    def report(name: str, sources: list[tuple[str, float, float, float]]) -> Path:
        d = tmp_path / name
        d.mkdir()
        rows = [
            {
                "name": who,
                "returns": {"mean": mean, "min": low},
                "rules": [{"name": "reload-on-forward", "rate": rate}],
            }
            for who, mean, low, rate in sources
        ]
        data = {"episodes": 20, "seed": 0, "behavior": {"name": "killbox"}, "sources": rows}
        (d / "retention.json").write_text(__import__("json").dumps(data))
        return d

    a = report("a", [("killbox", 57.7, 6, 1.0), ("refined", 60.0, 3, 0.97), ("clone", 59.75, 2, 0.935)])
    table = tool.headline([a])
    assert table.splitlines()[4:] == [
        "| machine (killbox) | 57.70 | 6 | 100.0% |",
        "| clone | 59.75 | 2 | 93.5% |",
        "| refined | 60.00 | 3 | 97.0% |",
    ]
    doc = "text\n\n" + "\n".join(table.splitlines()[2:]) + "\n\nmore\n"
    assert tool.differences(table, doc) == []
    changed = doc.replace("| refined | 60.00 |", "| refined | 61.00 |")
    (diff,) = tool.differences(table, changed)
    assert diff.startswith("refined: quoted | refined | 61.00") and "measured | refined | 60.00" in diff
    assert tool.differences(table, "no table here") == ["quotes no table with this header"]
