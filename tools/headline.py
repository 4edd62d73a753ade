"""The demo's last word: one table of the machine, the clone and the refined policy from retention reports.

    python tools/headline.py REPORT_DIR [REPORT_DIR ...] [RRD] [--expect DOC.md]

Reads each ``REPORT_DIR/retention.json`` (written by ``opfor retention ... --out REPORT_DIR``)
and prints, per source, the mean and lowest episode return and each rule's rate on the reports'
episodes, then where the reports and the rerun recording are. The first report gives the
machine's row; each report adds the sources not already in the table, in the pipeline's order
(``opfor retention REFINED --against CLONE`` lists the refined policy first: the clone comes
before it), so a second report of the shielded policy (``opfor retention REFINED --shield RULE``)
adds one row.

``--expect DOC.md`` compares the rows with the table the document quotes (the one whose header is
this table's) and says which figures differ: ``make demo`` checks docs/tutorial.md's figures so.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def headline(reports: list[Path]) -> str:
    """The table as markdown (what the README shows)."""
    first = json.loads((reports[0] / "retention.json").read_text())
    names = [r["name"] for r in first["sources"][0]["rules"]]
    lines = [
        f"{first['episodes']} episodes of seed {first['seed']} "
        "(policies marked sampled sample their actions):",
        "",
        "| | mean return | lowest episode | " + " | ".join(names) + " |",
        "|---|---|---|" + "---|" * len(names),
    ]
    seen: set[str] = set()
    for i, report in enumerate(reports):
        data = first if i == 0 else json.loads((report / "retention.json").read_text())
        if (data["episodes"], data["seed"]) != (first["episodes"], first["seed"]):
            raise SystemExit(f"{report}: other episodes than {reports[0]}; the rows would not compare")
        reference, checked, *against = data["sources"]
        for s in ([reference] if i == 0 else []) + [*against, checked]:
            who = f"machine ({data['behavior']['name']})" if s is reference else s["name"]
            if who in seen:
                continue
            seen.add(who)
            rates = {r["name"]: r["rate"] for r in s["rules"]}
            cells = ["n/a" if rates.get(n) is None else f"{100 * rates[n]:.1f}%" for n in names]
            returns = f"{s['returns']['mean']:.2f} | {s['returns']['min']:.0f}"
            lines.append(f"| {who} | {returns} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def quoted_rows(table: str, document: str) -> dict[str, str]:
    """The rows, by their first cell, of the table in ``document`` whose header is ``table``'s."""
    lines = table.splitlines()
    header = next(line for line in lines if line.startswith("| |"))
    doc = document.splitlines()
    if header not in doc:
        return {}
    rows = {}
    for line in doc[doc.index(header) + 2 :]:
        if not line.startswith("|"):
            break
        rows[line.split("|")[1].strip()] = line
    return rows


def differences(table: str, document: str) -> list[str]:
    """Where the measured ``table`` and the one ``document`` quotes differ (empty: they agree)."""
    quoted = quoted_rows(table, document)
    if not quoted:
        return ["quotes no table with this header"]
    measured = {line.split("|")[1].strip(): line for line in table.splitlines()[4:] if line.startswith("|")}
    out = []
    for name in [*measured, *(n for n in quoted if n not in measured)]:
        if measured.get(name) != quoted.get(name):
            out.append(
                f"{name}: quoted {quoted.get(name, 'nothing')}, measured {measured.get(name, 'nothing')}"
            )
    return out


def main(argv: list[str]) -> int:
    """Print the table and where the reports and recording are."""
    expect = None
    if "--expect" in argv:
        i = argv.index("--expect")
        if i + 1 >= len(argv):
            print("--expect needs a markdown file", file=sys.stderr)
            return 1
        expect, argv = Path(argv[i + 1]), argv[:i] + argv[i + 2 :]
    reports = [Path(a) for a in argv if (Path(a) / "retention.json").is_file()]
    rrd = [a for a in argv if a.endswith(".rrd")]
    if not reports or len(reports) + len(rrd) != len(argv):
        print(
            "usage: python tools/headline.py REPORT_DIR [REPORT_DIR ...] [RRD]  (each REPORT_DIR holds "
            "retention.json)",
            file=sys.stderr,
        )
        return 1
    table = headline(reports)
    print(table)
    print()
    for report in reports:
        print(f"report: {report / 'report.html'}")
    for path in rrd:
        print(f"rerun recording: {path} (open it with .venv/bin/rerun {path})")
    if expect is not None:
        # A note, not a failure: another CPU's float rounding may steer an episode elsewhere.
        diff = differences(table, expect.read_text())
        if diff:
            print(f"note: these figures differ from what {expect} quotes:")
            for line in diff:
                print(f"  {line}")
        else:
            print(f"the same figures as {expect} quotes")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
