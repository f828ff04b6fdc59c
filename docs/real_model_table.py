"""Print docs/real-model.md's tables from the JSON that docs/real-model.sh writes.

python3 docs/real_model_table.py /tmp/graspbag-real
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

RECIPES = [
    "scratch",
    "synthinit",
    "synthinit-strong",
    "synthinit-strong-m1",
    "synthinit-gentle",
    "synthinit-gentle-m1",
    "synthinit-m1",
]


def pct(v: float) -> str:
    return f"{100 * v:.1f}"


def main(out: Path) -> None:
    print(
        "| recipe | fold 0 | fold 1 | fold 2 | fold 3 | fold 4 | **mean top-1** | mean lower | mean upper | no-grasp rate | training wall time, 5 folds, 1 thread |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in RECIPES:
        path = out / f"{name}.json"
        if not path.exists():
            continue
        r = json.loads(path.read_text())
        folds = " | ".join(f"{pct(f['top1'])} / {pct(f['lower'])} / {pct(f['upper'])}" for f in r["folds"])
        took = (
            (out / f"{name}.time").read_text().split(":")[1].strip().replace(" of training", "")
            if (out / f"{name}.time").exists()
            else ""
        )
        m = r["mean"]
        print(
            f"| {name} | {folds} | **{pct(m['top1'])}** | {pct(m['lower'])} | {pct(m['upper'])} | {pct(m['no_grasp_rate'])} | {took} |"
        )
    print()
    print("| recipe | top-1 with the too-wide gate | without it | GMM NLL ranking | peak ranking |")
    print("|---|---|---|---|---|")
    for name in RECIPES:
        gated, free = out / f"{name}.json", out / f"{name}-nogate.json"
        if gated.exists() and free.exists():
            g, f = json.loads(gated.read_text())["mean"], json.loads(free.read_text())["mean"]
            print(
                f"| {name} | {pct(g['top1'])} | {pct(f['top1'])} | {pct(g['top1_by_score']['nll'])} | {pct(g['top1_by_score']['peak'])} |"
            )


def mean_line(out: Path, name: str) -> str:
    m = json.loads((out / f"{name}.json").read_text())["mean"]
    return f"recipe {name}: top-1 {pct(m['top1'])} %, lower {pct(m['lower'])} %, upper {pct(m['upper'])} %"


if __name__ == "__main__":
    if len(sys.argv) > 3 and sys.argv[2] == "--mean":
        print(mean_line(Path(sys.argv[1]), sys.argv[3]))
    else:
        main(Path(sys.argv[1] if len(sys.argv) > 1 else "/tmp/graspbag-real"))
