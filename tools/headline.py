"""The demo's last word: one table of the machine, the clone and the refined policy from retention reports.

    python tools/headline.py REPORT_DIR [REPORT_DIR ...] [RRD]

Reads each ``REPORT_DIR/retention.json`` (written by ``opfor retention ... --out REPORT_DIR``)
and prints, per source, the mean and lowest episode return and each rule's rate on the reports'
episodes, then where the reports and the rerun recording are. The first report gives the
machine's row; each report adds the sources not already in the table, in the pipeline's order
(``opfor retention REFINED --against CLONE`` lists the refined policy first: the clone comes
before it), so a second report of the shielded policy (``opfor retention REFINED --shield RULE``)
adds one row.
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


def main(argv: list[str]) -> int:
    """Print the table and where the reports and recording are."""
    reports = [Path(a) for a in argv if (Path(a) / "retention.json").is_file()]
    rrd = [a for a in argv if a.endswith(".rrd")]
    if not reports or len(reports) + len(rrd) != len(argv):
        print(
            "usage: python tools/headline.py REPORT_DIR [REPORT_DIR ...] [RRD]  (each REPORT_DIR holds "
            "retention.json)",
            file=sys.stderr,
        )
        return 1
    print(headline(reports))
    print()
    for report in reports:
        print(f"report: {report / 'report.html'}")
    for path in rrd:
        print(f"rerun recording: {path} (open it with .venv/bin/rerun {path})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
