"""The measurement chain, detect then compensate, as one in-process object.

The live services run the same two cores (``Tracker`` in detect, ``Compensator`` in compensate); the offline
``bridgecam process`` and the accuracy benchmarks run them through this class, so there is one code path for the
numbers.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from bridgecam.compensate.compensator import Compensator
from bridgecam.detect.frameview import FrameView
from bridgecam.detect.tracker import Tracker
from bridgecam.schemas.site import SiteConfig
from bridgecam.schemas.types import FrameObservations, FrameResult


@dataclass
class PipelineCounts:
    frames: int = 0
    bad_frames: int = 0
    displacements: int = 0
    events: int = 0
    lost: dict[str, int] = field(default_factory=dict)


class MeasurementPipeline:
    """Tracker + Compensator for one site."""

    def __init__(self, site: SiteConfig, compensator: Compensator | None = None) -> None:
        self.site = site
        self.tracker = Tracker(site)
        self.compensator = compensator if compensator is not None else Compensator(site)
        self.counts = PipelineCounts()

    def step(self, view: FrameView, seq: int, t_capture_ns: int) -> tuple[FrameObservations, FrameResult]:
        obs = self.tracker.process(view, seq, t_capture_ns)
        result = self.compensator.process(obs)
        self.counts.frames += 1
        self.counts.displacements += len(result.displacements)
        self.counts.events += len(result.events)
        for tid, t in obs.targets.items():
            if not t.usable:
                self.counts.lost[tid] = self.counts.lost.get(tid, 0) + 1
        return obs, result
