"""One episode at a time through panoptes' ShardWriter, with the JPEG encoding on a writer thread so
a 30 Hz control loop keeps its rate. The writer is only touched from that thread, so episode ids
and commits never race. Teleoperation and rollout recording both use this."""

from __future__ import annotations

import logging
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

from panoptes.data.schema import StepRecord
from panoptes.data.writer import EpisodeEntry, EpisodeRecorder, ShardWriter
from panoptes_hw.deps import require

logger = logging.getLogger(__name__)


class EpisodeStream:
    def __init__(self, writer: ShardWriter, max_pending_steps: int = 60) -> None:
        # The writer imports webdataset (and with it torch) on its first episode: do it now, not
        # inside the control loop, where it would stall the robot for seconds.
        require("webdataset", "recording episodes")
        self.writer = writer
        self.max_pending_steps = max_pending_steps
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="episode-writer")
        self._recorder: EpisodeRecorder | None = None
        self._inflight: deque[Future] = deque()
        self.episode_id: str | None = None
        self.steps = 0

    @property
    def open(self) -> bool:
        return self._recorder is not None

    def start(self) -> str:
        if self._recorder is not None:
            raise RuntimeError(f"episode {self.episode_id} is still open; finish it first")
        self._recorder = self._executor.submit(self.writer.episode).result()
        self.episode_id, self.steps = self._recorder.episode_id, 0
        return self.episode_id

    def add(self, step: StepRecord) -> None:
        """Queue a step for encoding; waits only when ``max_pending_steps`` are still queued."""
        if self._recorder is None:
            raise RuntimeError("no episode is open; start() one first")
        self._inflight.append(self._executor.submit(self._recorder.add, step))
        self.steps += 1
        while len(self._inflight) > self.max_pending_steps:
            self._inflight.popleft().result()  # back-pressure: the writer fell behind
        while self._inflight and self._inflight[0].done():
            self._inflight.popleft().result()  # surface writer errors now

    def finish(self, save: bool, info: dict[str, Any] | None = None) -> EpisodeEntry | None:
        """Commit the episode whole (``save``) or discard it; returns the entry when saved."""
        rec = self._recorder
        if rec is None:
            return None
        self._recorder = None
        try:
            for f in self._inflight:
                f.result()
        except BaseException:
            self._executor.submit(rec.discard).result()  # a step failed: never save half an episode
            raise
        finally:
            self._inflight.clear()
        entry = self._executor.submit(lambda: rec.commit(info) if save else rec.discard()).result()
        logger.info("%s episode %s (%d steps)", "saved" if save and entry else "discarded", rec.episode_id, self.steps)
        return entry if save else None

    def close(self) -> None:
        """Discard an episode still open (never half-write it) and stop the writer thread."""
        if self._recorder is not None:
            self.finish(save=False)
        self._executor.shutdown(wait=True)
