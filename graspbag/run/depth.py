"""Depth images paired with colour frames by stamp (``graspbag run --depth-topic``), and made ready for
a model that sees depth.

The reader sees messages in log-time order. A colour frame waits (in order, with the others after it)
until the depth topic has passed its stamp by the tolerance, or the recording ends, or too many frames
wait (a depth topic that stopped); then it takes the depth image nearest its stamp within the
tolerance. A frame with none is an error record that says how far the nearest one was; it is never
dropped. Depth images older than every waiting frame's window are let go, so memory stays bounded.

Holes (no return: 0) are filled before the crop (:func:`graspbag.datasets.preprocess.fill_depth_holes`).
"""

from __future__ import annotations

import bisect
import collections
from collections.abc import Iterator
from dataclasses import dataclass, field

from graspbag.io.images import DepthFrame
from graspbag.run.sinks import FrameResult

MAX_WAITING = 64  #: colour frames held for their depth before they are paired with what has come


@dataclass
class DepthPairs:
    """Pairing state of one run: the depth images seen and the colour frames waiting for theirs."""

    topic: str
    tolerance_ns: int
    stamps: list[int] = field(default_factory=list)  #: depth stamps, sorted
    images: list[DepthFrame] = field(default_factory=list)  #: in the order of ``stamps``
    waiting: collections.deque[tuple[FrameResult, object, int]] = field(default_factory=collections.deque)
    messages: int = 0  #: depth messages read
    undecodable: int = 0  #: depth messages that did not decode
    first_error: str = ""
    paired: int = 0
    unpaired: int = 0

    def add_depth(self, frame: DepthFrame) -> None:
        i = bisect.bisect(self.stamps, frame.stamp_ns)
        self.stamps.insert(i, frame.stamp_ns)
        self.images.insert(i, frame)

    def wait(self, r: FrameResult, fields: object, stamp_ns: int) -> None:
        self.waiting.append((r, fields, stamp_ns))

    def ready(self, finished: bool = False) -> Iterator[tuple[FrameResult, object]]:
        """The waiting frames that can be paired now (all of them once ``finished``), in order, each
        with its depth attached (``r.depth``) or its error recorded."""
        while self.waiting:
            r, fields, stamp = self.waiting[0]
            passed = bool(self.stamps) and self.stamps[-1] >= stamp + self.tolerance_ns
            if not (finished or passed or len(self.waiting) > MAX_WAITING):
                return
            self.waiting.popleft()
            self._pair(r, stamp)
            yield r, fields
        self._forget()

    def _pair(self, r: FrameResult, stamp: int) -> None:
        if r.error is not None:  # it did not deserialise: its error record says so already
            return
        i = bisect.bisect(self.stamps, stamp)
        near = [j for j in (i - 1, i) if 0 <= j < len(self.stamps)]
        best = min(near, key=lambda j: abs(self.stamps[j] - stamp), default=None)
        if best is not None and abs(self.stamps[best] - stamp) <= self.tolerance_ns:
            r.depth = self.images[best].depth_m
            self.paired += 1
            return
        self.unpaired += 1
        nearest = (
            f"the nearest is {abs(self.stamps[best] - stamp) / 1e6:.1f} ms away"
            if best is not None
            else "none was read"
        )
        ch = r.message.channel
        r.error = (
            f"{ch.topic} @ {r.message.log_time_ns} ns: no depth image on {self.topic} within "
            f"{self.tolerance_ns / 1e6:g} ms of its stamp {stamp} ns ({nearest}); --depth-tolerance widens it"
        )

    def _forget(self) -> None:
        """Let go of depth images no waiting frame (nor a later one) can pair with."""
        if not self.stamps:
            return
        horizon = self.waiting[0][2] if self.waiting else self.stamps[-1]
        keep = bisect.bisect_left(self.stamps, horizon - self.tolerance_ns)
        keep = min(keep, len(self.stamps) - 1)  # the newest stays: the next frame may pair with it
        if keep > 0:
            del self.stamps[:keep], self.images[:keep]

    def record(self) -> dict[str, object]:
        """For the summary and the metadata."""
        out: dict[str, object] = {
            "topic": self.topic,
            "tolerance_ms": self.tolerance_ns / 1e6,
            "messages": self.messages,
            "frames_paired": self.paired,
            "frames_unpaired": self.unpaired,
        }
        if self.undecodable:
            out["undecodable"], out["first_error"] = self.undecodable, self.first_error
        return out
