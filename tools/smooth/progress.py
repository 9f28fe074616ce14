"""`fidex smooth`'s progress: a bar on a terminal (frames, frames/s, ETA), one line per episode otherwise.

Frame counts arrive from the episode smoothed in this process; episodes smoothed elsewhere (worker
processes, Ray) count whole when they finish.
"""

from __future__ import annotations

import time
from typing import TextIO

BAR_WIDTH = 28
REDRAW_S = 0.2  # a terminal is redrawn at most this often


class Progress:
    def __init__(self, stream: TextIO, total_frames: int, episodes: int):
        self._stream = stream
        self._tty = bool(getattr(stream, "isatty", lambda: False)())
        self._total, self._episodes = max(total_frames, 1), episodes
        self._finished_frames = 0  # of episodes done or failed
        self._current: dict[str, int] = {}  # episode name -> frames done so far, for those in this process
        self._done = self._failed = 0
        self._started = time.perf_counter()
        self._drawn = 0.0

    def frames(self, job, done: int) -> None:
        """`done` frames of `job`'s episode are through (called from the process smoothing it)."""
        self._current[job.episode.name] = done
        if self._tty and time.perf_counter() - self._drawn >= REDRAW_S:
            self._draw()

    def done(self, episode, summary: dict) -> None:
        self._finish_episode(episode)
        self._done += 1
        counts = ", ".join(f"{count} {status}" for status, count in sorted(summary["status_counts"].items()))
        self._line(f"{episode.name}: {summary['frames']} frames in {summary['processing_s']:.1f} s "
                   f"({summary['frames_per_s']:.1f} frames/s): {counts}")

    def failed(self, episode, reason: str) -> None:
        self._finish_episode(episode)
        self._failed += 1
        self._line(f"{episode.name}: failed: {reason}")

    def finish(self, seconds: float) -> None:
        frames = self._finished_frames
        failed = f", {self._failed} failed" if self._failed else ""
        self._line(f"{self._done} of {self._episodes} episodes smoothed{failed}: {frames} frames in {seconds:.1f} s "
                   f"({frames / max(seconds, 1e-9):.1f} frames/s)")

    def _finish_episode(self, episode) -> None:
        self._current.pop(episode.name, None)
        self._finished_frames += episode.frame_count

    def _line(self, text: str) -> None:
        if self._tty:
            self._stream.write("\r\033[K")
        self._stream.write(text + "\n")
        if self._tty and self._done + self._failed < self._episodes:
            self._draw()
        self._stream.flush()

    def _draw(self) -> None:
        self._drawn = time.perf_counter()
        frames = self._finished_frames + sum(self._current.values())
        share = min(frames / self._total, 1.0)
        elapsed = self._drawn - self._started
        rate = frames / elapsed if elapsed > 0 else 0.0
        eta = f"{(self._total - frames) / rate:.0f} s" if rate > 0 else "?"
        filled = round(share * BAR_WIDTH)
        self._stream.write(f"\r\033[K[{'#' * filled}{'.' * (BAR_WIDTH - filled)}] {frames}/{self._total} frames  "
                           f"{rate:.1f} frames/s  ETA {eta}  episodes {self._done + self._failed}/{self._episodes}")
        self._stream.flush()
