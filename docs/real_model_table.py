"""Print docs/real-model.md's tables from the JSON that docs/real-model.sh writes.

python3 docs/real_model_table.py /tmp/graspbag-real             # the 5-fold object-wise recipes
python3 docs/real_model_table.py OUT --nested                   # nested cross-validation
python3 docs/real_model_table.py OUT --select HALF              # the recipe chosen on HALF's inner folds
python3 docs/real_model_table.py OUT --beside RECIPE            # a recipe measured beside the selection
python3 docs/real_model_table.py OUT --measured-beside RECIPE N [--refit]  # graspbag models' line for it
python3 docs/real_model_table.py OUT --ensemble                 # test-time transforms and ranking scores
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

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


#: the selection's candidates, fixed when the shipped model was chosen (lite0-chain-192, added later, is
#: measured beside them: docs/real-model.sh, STAGE=estimate RECIPE=lite0-chain-192)
NESTED = ["demo-only", "big-only", "synthinit", "cotrain", "bigsynth", "bigsynth-cotrain", "lite0-chain"]
INFERENCE = {"": "plain", "+pool4": "pooled TTA x4", "+pool8": "pooled TTA x8"}


def _split(chosen: str) -> tuple[str, str]:
    """recipe+poolN → (recipe, "+poolN"); a plain choice → (recipe, "")."""
    name, sep, n = chosen.partition("+pool")
    return name, f"{sep}{n}"


def _estimate_file(suffix: str) -> str:
    return suffix.removeprefix("+") if suffix else "plain"


def _report(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text()) if path.exists() else None


def select(out: Path, half: str) -> str:
    """The recipe and inference with the best mean inner-fold top-1 (ties: the simpler, listed first);
    ``half`` "all": the best mean over both halves' inner folds (the shipped model's choice)."""
    best, key = -1.0, ""
    halves = ("0", "1") if half == "all" else (half,)
    for name in NESTED:
        for suffix in INFERENCE:
            reports = [_report(out / f"n{h}-{name}{suffix}.json") for h in halves]
            if all(r is not None for r in reports):
                top1 = sum(r["mean"]["top1"] for r in reports if r is not None) / len(reports)
                if top1 > best:
                    best, key = top1, name + suffix
    if not key:
        raise SystemExit(f"{out}: no inner-fold results for half {half} (run STAGE=nested first)")
    return key


def _pooled(reports: list[dict[str, Any] | None], key: str = "top1") -> tuple[int, float, list[float]] | None:
    """(images, ``key`` over both held-out halves weighted by their images, per half) of the halves'
    held-out reports; None when one is missing."""
    if any(r is None for r in reports):
        return None
    folds = [r["folds"][0] for r in reports if r is not None]
    images = sum(f["images"] for f in folds)
    return images, sum(f["images"] * f[key] for f in folds) / images, [f[key] for f in folds]


def _held_out(
    out: Path, suffix: str, recipe: str = "", halves: tuple[str, ...] = ("0", "1"), refit: bool = False
) -> list[Any]:
    """The held-out halves' reports at an inference (``suffix``), of the selection's choice or, with
    ``recipe``, of that recipe measured beside it; ``refit``: decoded with ``--refit-no-grasp``."""
    tag = f"-{recipe}" if recipe else ""
    end = "-refit" if refit else ""
    return [_report(out / f"n{h}-estimate{tag}-{_estimate_file(suffix)}{end}.json") for h in halves]


def estimate(out: Path, inference: str = "chosen") -> tuple[int, float, list[float]] | None:
    """(images, top-1, per half) of the recipes chosen without their held-out half, measured on it with
    the chosen inference (or "plain": the same models with plain inference)."""
    reports = []
    for half in ("0", "1"):
        suffix = _split(select(out, half))[1] if inference == "chosen" else ""
        reports += _held_out(out, suffix, halves=(half,))
    return _pooled(reports)


def measured_line(out: Path) -> str:
    """What ``graspbag models`` says of the shipped model."""
    found = estimate(out)
    if found is None:
        raise SystemExit(f"{out}: no held-out estimate (run STAGE=estimate first)")
    images, top1, halves = found
    plain = estimate(out, "plain")
    assert plain is not None
    chosen = select(out, "all")
    suffix = _split(chosen)[1]
    inference = f" (evaluate --tta {suffix.removeprefix('+pool')} --tta-pool)" if suffix else ""
    return (
        f"nested object-wise CV on the 50-image Cornell sample (recipe and inference chosen on inner folds "
        f"only): {pct(top1)} % top-1 on {images} held-out images of unseen objects (halves "
        f"{' / '.join(pct(t) for t in halves)} %), {pct(plain[1])} % with plain inference (graspbag run); "
        f"shipped: recipe {_split(chosen)[0]}{inference}"
    )


def beside(out: Path, recipe: str) -> None:
    """A recipe measured beside the selection (STAGE=estimate RECIPE=...): per inference, its inner-fold
    mean top-1 per half, and on the held-out halves its top-1 and upper limit per half and over both,
    with the selection's choice's held-out figures at the same inference."""
    print(f"{recipe} | inner half 0 / 1 | held out half 0 / 1 | held out (both) | upper (both) | selection's")
    for suffix, name in INFERENCE.items():
        inner = [_report(out / f"n{h}-{recipe}{suffix}.json") for h in (0, 1)]
        reports = _held_out(out, suffix, recipe)
        held, upper = _pooled(reports), _pooled(reports, "upper")
        if held is None or upper is None or any(r is None for r in inner):
            continue
        theirs = _pooled(_held_out(out, suffix))
        print(
            f"{name} | {' / '.join(pct(r['mean']['top1']) for r in inner if r is not None)} | "
            f"{' / '.join(pct(t) for t in held[2])} | {pct(held[1])} | {pct(upper[1])} | "
            f"{pct(theirs[1]) if theirs else '-'}"
        )


def measured_beside(out: Path, recipe: str, tta: int, refit: bool = False) -> str:
    """What ``graspbag models`` says of a shipped model of a recipe measured beside the selection
    (``beside``), run with ``tta`` transforms by default (1, 4 or 8); ``refit``: its inference refits a
    frame with no grasp (the held-out figures with ``-refit``, and the five object-wise folds' of
    STAGE=imagenet where they were measured)."""
    figures = {}
    for suffix in INFERENCE:
        found = _pooled(_held_out(out, suffix, recipe, refit=refit))
        if found is None:
            raise SystemExit(f"{out}: no held-out figures of {recipe} (STAGE=estimate RECIPE={recipe})")
        figures[int(suffix.removeprefix("+pool") or 1)] = found

    def how(n: int) -> str:
        return "the single pass" if n == 1 else f"{n} test-time transforms ranked together (--tta {n})"

    images, top1, halves = figures[tta]
    others = "; ".join(f"{pct(v[1])} % with {how(n)}" for n, v in figures.items() if n != tta)
    decoding = " and a frame with no grasp fitted again about each map's peak" if refit else ""
    folds = _report(out / f"in-{recipe}-x{tta}{'-refit' if refit else ''}.json")
    five = f"; five object-wise folds: {pct(folds['mean']['top1'])} %" if folds else ""
    return (
        f"nested object-wise CV on the 50-image Cornell sample (the recipe fixed, trained on each half and "
        f"measured once on the other; measured beside the inner-fold selection, docs/real-model.md): "
        f"{pct(top1)} % top-1 on {images} held-out images of unseen objects (halves "
        f"{' / '.join(pct(t) for t in halves)} %) with {how(tta)}{decoding}, its default{five}; {others}; "
        f"shipped: recipe {recipe}"
    )


def nested(out: Path) -> None:
    for half in (0, 1):
        print(f"Held-out half {half}: inner folds (top-1 per fold, percent)")
        print()
        print("| recipe | inference | inner fold 0 | 1 | 2 | **inner mean** | training, 3 folds |")
        print("|---|---|---|---|---|---|---|")
        for name in NESTED:
            took = out / f"n{half}-{name}.time"
            for suffix, label in INFERENCE.items():
                r = _report(out / f"n{half}-{name}{suffix}.json")
                if r is None:
                    continue
                folds = " | ".join(pct(f["top1"]) for f in r["folds"])
                t = (
                    took.read_text().split(":")[1].strip().replace(" of training", "")
                    if took.exists()
                    else ""
                )
                print(
                    f"| {name} | {label} | {folds} | **{pct(r['mean']['top1'])}** | {t if not suffix else ''} |"
                )
        chosen = select(out, str(half))
        name, suffix = _split(chosen)
        inner = _report(out / f"n{half}-{chosen}.json")
        assert inner is not None
        est = _report(out / f"n{half}-estimate-{_estimate_file(suffix)}.json")
        other = _report(out / f"n{half}-estimate-{'plain' if suffix else 'pool4'}.json")
        print()
        line = f"Chosen: {name}, {INFERENCE[suffix]}; its inner mean (the old-style figure) {pct(inner['mean']['top1'])} %"
        if est is not None:
            f = est["folds"][0]
            line += f"; on the held-out half ({f['images']} images): **{pct(f['top1'])} %** top-1"
            line += f", lower {pct(f['lower'])}, upper {pct(f['upper'])}"
            if other is not None:
                line += f" (with the other inference, not chosen: {pct(other['folds'][0]['top1'])} %)"
        print(line + ".")
        print()
    found = estimate(out)
    if found is not None:
        images, top1, halves = found
        each = " and ".join(pct(t) for t in halves)
        print(f"Nested estimate: {pct(top1)} % top-1 over the {images} held-out images ({each} % per half).")
        print(f"The shipped model's choice (best mean over both halves' inner folds): {select(out, 'all')}.")


def mean_line(out: Path, name: str) -> str:
    m = json.loads((out / f"{name}.json").read_text())["mean"]
    return f"recipe {name}: top-1 {pct(m['top1'])} %, lower {pct(m['lower'])} %, upper {pct(m['upper'])} %"


SCORES = ("template", "nll", "peak", "consensus")


def _ensemble_row(label: str, files: list[Path]) -> str | None:
    """One row: top-1 under each score and the upper limit, pooled over the files' images."""
    found = [json.loads(f.read_text()) for f in files if f.exists()]
    if not found:
        return None
    images = sum(r["mean"]["images"] for r in found)

    def mean(get: Any) -> float:
        return sum(get(r["mean"]) * r["mean"]["images"] for r in found) / images

    cells = [pct(mean(lambda m, s=s: m["top1_by_score"][s])) for s in SCORES]
    return f"| {label} | {images} | " + " | ".join(cells) + f" | {pct(mean(lambda m: m['upper']))} |"


def ensemble(out: Path) -> None:
    """STAGE=ensemble: top-1 under each ranking score at 1, 2, 4, 8 pooled transforms, and the best
    hypothesis (upper limit); the recipes' rows pool both halves' inner folds (every image once per half)."""
    print(
        "| model, transforms | images | "
        + " | ".join(f"top-1 {s}" for s in SCORES)
        + " | upper (best hypothesis) |"
    )
    print("|---|---|" + "---|" * (len(SCORES) + 1))
    rows = [_ensemble_row(f"demo (no real image), x{n}", [out / f"e-demo-x{n}.json"]) for n in (1, 2, 4, 8)]
    for name in ("synthinit", "synthinit-circle", "synthinit-m10", "synthinit-192", "distill"):
        for n in (1, 4, 8):
            rows.append(
                _ensemble_row(f"{name}, inner folds, x{n}", [out / f"e{h}-{name}-x{n}.json" for h in (0, 1)])
            )
    for n in (1, 4, 8):
        files = [out / f"e{h}-estimate-x{n}.json" for h in (0, 1)]
        rows.append(_ensemble_row(f"**nested estimate**, held-out halves, x{n}", files))
    for n in (1, 2, 4):
        files = [out / f"s{h}-estimate-x{n}.json" for h in (0, 1)]
        rows.append(_ensemble_row(f"**nested estimate, single pass chosen per half**, held out, x{n}", files))
    for row in rows:
        if row is not None:
            print(row)


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[2] == "--ensemble":
        ensemble(Path(sys.argv[1]))
        sys.exit(0)
    if len(sys.argv) > 3 and sys.argv[2] == "--mean":
        print(mean_line(Path(sys.argv[1]), sys.argv[3]))
    elif len(sys.argv) > 3 and sys.argv[2] == "--select":
        print(select(Path(sys.argv[1]), sys.argv[3]))
    elif len(sys.argv) > 2 and sys.argv[2] == "--measured":
        print(measured_line(Path(sys.argv[1])))
    elif len(sys.argv) > 4 and sys.argv[2] == "--measured-beside":
        print(measured_beside(Path(sys.argv[1]), sys.argv[3], int(sys.argv[4]), "--refit" in sys.argv[5:]))
    elif len(sys.argv) > 3 and sys.argv[2] == "--beside":
        beside(Path(sys.argv[1]), sys.argv[3])
    elif len(sys.argv) > 2 and sys.argv[2] == "--nested":
        nested(Path(sys.argv[1]))
    else:
        main(Path(sys.argv[1] if len(sys.argv) > 1 else "/tmp/graspbag-real"))
