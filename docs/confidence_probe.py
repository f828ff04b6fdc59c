"""Would the network's own confidence rank better than the template score? A probe (docs/real-model.md).

python3 docs/confidence_probe.py SAMPLE_DIR OUT [--views]

OUT is docs/real-model.sh's output directory after ``STAGE=estimate RECIPE=lite0-chain-256``: its two
models trained on the objects outside each held-out half (``n{half}-selected-lite0-chain-256.pt``).
For each half, a confidence output per head (a 3x3 convolution on the decoder's last features, as
the heads are) is trained on the frozen model's features of its training images (12 augmented copies
each; ``--views``: and the eight test-time views), to predict whether that head's decoded grasp
passes the rectangle metric (binary cross-entropy; a head's confidence is its confidence map averaged
under its own belief map, so it reads the place the head points at). Then the held-out half is ranked
both ways, the same maps: the template score against the confidence (the most confident valid
hypothesis), at 1, 4 and 8 test-time transforms ranked together; pooled over both halves by images.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from graspbag.core.grasp import Grasp
from graspbag.core.metric import is_correct
from graspbag.core.ranking import RankingConfig, RankingResult, rank_maps
from graspbag.core.transforms import Affine
from graspbag.datasets.cornell import GraspSample, read_cornell
from graspbag.datasets.preprocess import AugmentConfig, random_augmentation
from graspbag.datasets.splits import ImageKey, nested_split
from graspbag.model.checkpoint import load_checkpoint
from graspbag.model.inference import pool_views, prepare, tta_views, view_pixels

COPIES = 12


class Confidence(nn.Module):
    def __init__(self, channels: int, heads: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(channels, heads, 3, padding=1)

    def forward(self, features: torch.Tensor, maps: torch.Tensor) -> torch.Tensor:
        weight = maps.clamp_min(0)
        weight = weight / (weight.sum(dim=(2, 3), keepdim=True) + 1e-6)
        return (weight * self.conv(features)).sum(dim=(2, 3))  # type: ignore[no-any-return]


def correct(result: RankingResult, to_maps: list[Affine], samples: list[GraspSample]) -> np.ndarray:
    """(B, M) 1 where a hypothesis's grasp passes the rectangle metric against the sample's positives."""
    out = np.zeros(result.valid.shape, np.float32)
    for b, hypotheses in enumerate(result.all_hypotheses([Affine.identity()] * len(to_maps))):
        truth = [to_maps[b].apply_grasp(Grasp.from_corners(c)).corners() for c in samples[b].positives]
        for h in hypotheses:
            if h.grasp is not None:
                out[b, h.index] = float(is_correct(h.grasp, truth))
    return out


def training_set(net: Any, train: list[GraspSample], pre: Any, ranking: Any, views: bool) -> tuple[Any, ...]:
    rng = np.random.default_rng(0)
    feats, maps, labels, valid = [], [], [], []
    for s in train:
        image = s.read_image()
        h, w = image.shape[:2]
        prepared = [
            prepare(image, pre, random_augmentation(rng, AugmentConfig(), w, h) if k else None)
            for k in range(COPIES)
        ]
        pixels, to_maps = np.stack([p.pixels for p in prepared]), [p.to_map for p in prepared]
        if views:
            seen = tta_views(pre, w, h, 8)
            pixels = np.concatenate([pixels, view_pixels(image, seen, pre.input_px)])
            to_maps += [v.to_map for v in seen]
        f, m = forward(net, pixels)
        result = rank_maps(m.numpy(), ranking)
        feats.append(f.half())
        maps.append(m)
        labels.append(torch.from_numpy(correct(result, to_maps, [s] * len(to_maps))))
        valid.append(torch.from_numpy(result.valid))
    return torch.cat(feats), torch.cat(maps), torch.cat(labels), torch.cat(valid)


@torch.no_grad()
def forward(net: Any, pixels: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    features = net.forward_decoder(net.forward_features(net.normalise(torch.from_numpy(pixels))))
    return features, net.forward_head(features)


def fit(feats: torch.Tensor, maps: torch.Tensor, labels: torch.Tensor, valid: torch.Tensor) -> Confidence:
    torch.manual_seed(0)
    head = Confidence(feats.shape[1], maps.shape[1])
    optimiser = torch.optim.Adam(head.parameters(), lr=1e-3, weight_decay=1e-4)
    for _ in range(20):
        for idx in torch.randperm(len(feats)).split(16):
            logit, alive = head(feats[idx].float(), maps[idx]), valid[idx]
            loss = F.binary_cross_entropy_with_logits(logit[alive], labels[idx][alive])
            optimiser.zero_grad()
            loss.backward()  # type: ignore[no-untyped-call]
            optimiser.step()
    return head


def measure(
    net: Any, head: Confidence, test: list[GraspSample], pre: Any, ranking: Any, n: int
) -> np.ndarray:
    """Per image: (template right, confidence right, any hypothesis right)."""
    rows = []
    for s in test:
        image = s.read_image()
        views = tta_views(pre, image.shape[1], image.shape[0], n)
        f, m = forward(net, view_pixels(image, views, pre.input_px))
        with torch.no_grad():
            confidence = head(f, m).numpy().reshape(-1)  # view-major, as pool_views orders them
        result = rank_maps(pool_views(m.numpy(), views, m.shape[-1])[None], ranking)
        right = correct(result, [views[0].to_map], [s])[0] > 0
        valid = result.valid[0]
        best = int(np.argmax(np.where(valid, confidence, -np.inf)))
        rows.append((right[int(result.order[0, 0])], valid.any() and right[best], right.any()))
    return np.asarray(rows, dtype=float)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sample", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--views", action="store_true", help="train on the test-time views too")
    args = parser.parse_args()
    samples = read_cornell(args.sample).samples
    keys = [ImageKey(s.image_id, s.object_id, s.shape_class) for s in samples]
    pooled: dict[int, list[np.ndarray]] = {1: [], 4: [], 8: []}
    for half in (0, 1):
        ckpt = load_checkpoint(args.out / f"n{half}-selected-lite0-chain-256.pt")
        net, pre, ranking = ckpt.build().eval(), ckpt.preprocess(), ckpt.ranking(RankingConfig())
        held, _ = nested_split(keys, half)
        train = [s for s in samples if s.image_id not in held]
        head = fit(*training_set(net, train, pre, ranking, args.views))
        for n in pooled:
            rows = measure(net, head, [s for s in samples if s.image_id in held], pre, ranking, n)
            pooled[n].append(rows)
            t, c, u = 100 * rows.mean(axis=0)
            print(
                f"half {half}, x{n}: template {t:.1f}, confidence {c:.1f}, upper {u:.1f} ({len(rows)} images)"
            )
    print("| transforms | template | confidence | upper |\n|---|---|---|---|")
    for n, parts in pooled.items():
        t, c, u = 100 * np.concatenate(parts).mean(axis=0)
        print(f"| {n} | {t:.1f} | {c:.1f} | {u:.1f} |")


if __name__ == "__main__":
    main()
