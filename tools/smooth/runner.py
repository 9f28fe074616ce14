"""Where `fidex smooth` runs its episodes: in this process, in worker processes, or as Ray tasks.

Episodes are independent, so they go to whichever pool the user picks through one interface:
`submit` a job, then collect outcomes as they complete. In this process a frame-level progress
callback reaches the terminal; elsewhere progress is an episode at a time.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
from typing import Callable, Iterator

from fidex.tools.smooth.episode import EpisodeJob, EpisodeOutcome, smooth_episode


class SmoothFailure(RuntimeError):
    """An episode that could not be smoothed, with its one-line reason."""

    def __init__(self, name: str, reason: str):
        super().__init__(f"{name}: {reason}")
        self.name, self.reason = name, reason

    def __reduce__(self):  # pickled across processes and Ray with both its fields
        return SmoothFailure, (self.name, self.reason)


def run_job(job: EpisodeJob, progress: Callable[[int], None] = lambda done: None) -> EpisodeOutcome:
    """One episode, its expected failures (a truncated video, a bad camera file) as a SmoothFailure
    that pickles across processes and Ray; anything else is a bug and propagates."""
    from fidex_graph.vision.camera import CameraError
    from fidex_graph.recordings import RecordingError

    try:
        return smooth_episode(job, progress)
    except (RecordingError, CameraError, ValueError) as err:
        raise SmoothFailure(job.episode.name, " ".join(str(err).split())) from None


class Pool:
    """Runs jobs and yields (job, outcome or SmoothFailure) as each completes."""

    def run(self, jobs: list[EpisodeJob]) -> Iterator[tuple[EpisodeJob, EpisodeOutcome | SmoothFailure]]:
        raise NotImplementedError

    def close(self) -> None:
        pass


class InProcess(Pool):
    def __init__(self, progress: Callable[[EpisodeJob, int], None]):
        self._progress = progress

    def run(self, jobs):
        for job in jobs:
            try:
                yield job, run_job(job, lambda done, job=job: self._progress(job, done))
            except SmoothFailure as failure:
                yield job, failure


class Processes(Pool):
    def __init__(self, workers: int):
        # spawn, not fork: the parent may hold OpenCV's and gtsam's threads, which fork does not copy.
        self._executor = concurrent.futures.ProcessPoolExecutor(workers, multiprocessing.get_context("spawn"))

    def run(self, jobs):
        futures = {self._executor.submit(run_job, job): job for job in jobs}
        for future in concurrent.futures.as_completed(futures):
            job = futures[future]
            try:
                yield job, future.result()
            except SmoothFailure as failure:
                yield job, failure

    def close(self) -> None:
        self._executor.shutdown(cancel_futures=True)


class Ray(Pool):
    def __init__(self, address: str):
        try:
            import ray
        except ImportError:
            raise SmoothFailure("--ray", "--ray needs ray, which is not installed: pip install 'fidex[ray]'") from None
        # Ray binds the machine's external address even when told loopback unless told this (FACTS.md).
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        self._ray = ray
        if address == "auto" and not _ray_running():
            ray.init(include_dashboard=False, logging_level="ERROR", log_to_driver=False)
        else:
            ray.init(address=address, include_dashboard=False, logging_level="ERROR", log_to_driver=False)
        self._task = ray.remote(run_job)

    def run(self, jobs):
        pending = {self._task.remote(job): job for job in jobs}
        while pending:
            done, _ = self._ray.wait(list(pending), num_returns=1)
            job = pending.pop(done[0])
            try:
                yield job, self._ray.get(done[0])
            except self._ray.exceptions.RayTaskError as err:  # the task's own exception, wrapped
                if not isinstance(err.cause, SmoothFailure):
                    raise
                yield job, err.cause

    def close(self) -> None:
        self._ray.shutdown()


def _ray_running() -> bool:
    return bool(os.environ.get("RAY_ADDRESS"))
