"""The demo's last word: one table of the machine, the clone and the refined policy from a retention report.

    python tools/headline.py REPORT_DIR [RRD]

Reads ``REPORT_DIR/retention.json`` (written by ``opfor retention ... --against CLONE --out
REPORT_DIR``) and prints, per source, the mean and lowest episode return and each rule's rate on
the report's episodes, then where the report and the rerun recording are.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def headline(report: Path) -> str:
    """The table as markdown (what the README shows)."""
    data = json.loads((report / "retention.json").read_text())
    names = [r["name"] for r in data["sources"][0]["rules"]]
    lines = [
        f"{data['episodes']} episodes of seed {data['seed']} (policies marked sampled sample their actions):",
        "",
        "| | mean return | lowest episode | " + " | ".join(names) + " |",
        "|---|---|---|" + "---|" * len(names),
    ]
    reference, checked, *against = data["sources"]
    # `opfor retention REFINED --against CLONE` lists the refined policy first: the table reads
    # in the pipeline's order, machine, then the --against sources, then the checked one.
    for s in [reference, *against, checked]:
        rates = {r["name"]: r["rate"] for r in s["rules"]}
        cells = ["n/a" if rates.get(n) is None else f"{100 * rates[n]:.1f}%" for n in names]
        who = f"machine ({data['behavior']['name']})" if s is reference else s["name"]
        lines.append(
            f"| {who} | {s['returns']['mean']:.2f} | {s['returns']['min']:.0f} | " + " | ".join(cells) + " |"
        )
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    """Print the table and where the report and recording are."""
    if not argv or not (Path(argv[0]) / "retention.json").is_file():
        print(
            "usage: python tools/headline.py REPORT_DIR [RRD]  (REPORT_DIR holds retention.json)",
            file=sys.stderr,
        )
        return 1
    report = Path(argv[0])
    print(headline(report))
    print(f"\nreport: {report / 'report.html'}")
    if len(argv) > 1:
        print(f"rerun recording: {argv[1]} (open it with .venv/bin/rerun {argv[1]})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
