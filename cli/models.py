"""``graspbag models``: the shipped checkpoints, what each is for, how it was trained and measured, the
inference it carries and its int8 network."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from .options import json_flag


@click.command(epilog="Examples:\n\n\b\n  graspbag models\n  graspbag models --json")
@json_flag
def models(as_json: bool) -> None:
    """The shipped models (choose one with --model NAME): label, training data, config, measured accuracy."""
    import json

    from graspbag.model.shipped import SHIPPED

    rows = [_row(name) for name in SHIPPED]
    if as_json:
        click.echo(json.dumps({"models": rows}))
        return
    for row in rows:
        _echo(row)


def _row(name: str) -> dict[str, Any]:
    """What ``graspbag models --json`` says of the shipped model ``name``."""
    from graspbag.model.checkpoint import load_checkpoint
    from graspbag.model.shipped import DEFAULT_MODEL, SHIPPED, shipped_path

    m, path = SHIPPED[name], shipped_path(name)
    row: dict[str, Any] = {"name": name, "label": m.label, "use_for": m.use, "default": name == DEFAULT_MODEL}
    if not path.is_file():
        return {**row, "path": None}
    ckpt = load_checkpoint(path)
    p = ckpt.provenance
    return {
        **row,
        "path": str(path),
        "size_mb": round(path.stat().st_size / 1e6, 1),
        "sha256": ckpt.sha256,
        "config": ckpt.config.as_dict(),
        "trained_on": f"{p.get('data_images', '?')} images ({Path(str(p.get('data', '?'))).name}), "
        f"{p.get('split', '?')}-wise split fold {p.get('fold', '?')}, {p.get('epochs', '?')} epochs",
        "max_opening_px": p.get("max_opening_px"),
        "poses": _poses(p),
        "measured": p.get("measured", ""),
        "inference": {
            "tta": ckpt.trained_with.tta,
            "pooling": "ranked together",
            "refit_no_grasp": ckpt.trained_with.refit_no_grasp,
        },
        "learned_ranking": p.get("learned_ranking"),
        "int8": p.get("int8"),
    }


def _echo(row: dict[str, Any]) -> None:
    """One shipped model as ``graspbag models`` prints it."""
    from graspbag.model.autoengine import MIN_INT8_AGREEMENT

    mark = " (default)" if row["default"] else ""
    click.echo(f"{row['name']}{mark}: {row['label']}")
    click.echo(f"  use for: {row['use_for']}")
    if row["path"] is None:
        click.echo("  not in this install")
        return
    c = row["config"]
    click.echo(
        f"  {c['backbone']} x{c['encoder_stages']} stages, M = {c['hypotheses']}, {c['input_px']} px input; "
        f"{row['size_mb']} MB; sha256 {row['sha256'][:12]}"
    )
    click.echo(f"  trained on: {row['trained_on']}")
    if row["max_opening_px"] is not None:
        click.echo(f"  too-wide gate: {row['max_opening_px']} px (the widest training positive x 1.25)")
    if row["poses"] is not None:
        poses = row["poses"]
        click.echo(
            f"  poses: its training copies turned by up to {poses['max_rotation_deg']:g} degrees, "
            + ("half of them mirrored" if poses["flip"] else "never mirrored")
            + (
                f"; --tta views it never trained on: {', '.join(poses['untrained_views'])}"
                if poses["untrained_views"]
                else "; every --tta view is a pose it trained on"
            )
        )
    tta = row["inference"]["tta"]
    click.echo(
        "  inference: "
        + ("the single pass" if tta == 1 else f"{tta} test-time transforms per frame, ranked together")
        + (
            ", a frame with no grasp fitted again about each map's peak (--refit-no-grasp)"
            if row["inference"]["refit_no_grasp"]
            else ""
        )
        + " (run and evaluate use it; --tta 1 is the single pass)"
    )
    if row.get("learned_ranking"):
        click.echo(f"  learned ranking (--score learned): {row['learned_ranking']['trained_on']}")
    if row.get("int8"):
        i8 = row["int8"]
        click.echo(
            f"  int8 ({i8.get('file', 'in the checkpoint')}, --precision int8): its top-1 grasp is fp32's on "
            f"{100 * float(i8.get('agreement', 0)):.1f} % of its {i8.get('calibration_images', '?')} calibration "
            "images (single pass)"
            + (
                f"; top-1 there with its inference (x{t['tta']}): int8 {100 * t['int8']:.1f} %, fp32 "
                f"{100 * t['fp32']:.1f} %"
                + (f", the same grasp on {100 * t['agreement']:.1f} %" if "agreement" in t else "")
                if (t := i8.get("top1_on_calibration"))
                else ""
            )
            + (
                ""
                if float(i8.get("agreement", 0)) >= MIN_INT8_AGREEMENT
                else f" (under {MIN_INT8_AGREEMENT}: --precision auto leaves it out, --precision int8 runs it)"
            )
        )
    if row["measured"]:
        click.echo(f"  measured: {row['measured']}")


def _poses(provenance: dict[str, Any]) -> dict[str, Any] | None:
    """The training copies' poses (rotation range, mirroring) and the test-time views outside them."""
    from graspbag.model.inference import untrained_views

    augment = provenance.get("train_config", {}).get("augment")
    if not isinstance(augment, dict) or "max_rotation_deg" not in augment:
        return None
    rotation, flip = float(augment["max_rotation_deg"]), bool(augment.get("flip", False))
    return {"max_rotation_deg": rotation, "flip": flip, "untrained_views": untrained_views(rotation, flip)}
