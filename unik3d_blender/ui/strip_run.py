"""A non-blocking strip run over the worker: what the modal operator drives from its timer.

`start()` sends the requests, `step()` (call it often, from Blender's main thread) ingests the
frames that arrived and says whether the run is over, `cancel()` kills the worker at once (the
frames done stay valid; running again resumes). Plain class, no operator: testable headless.
"""
from __future__ import annotations

import time

from ..errors import AddonError
from ..video.shot import ShotJob
from ..worker.protocol import LoadSettings, check_ok, take_reply


class StripRun:
    def __init__(self, job: ShotJob, python: str | None, load: LoadSettings | None = None):
        self.job = job
        self.python = python
        self.load = load or LoadSettings()
        self.worker = None
        self.rid: int | None = None
        self.stage = "idle"          # idle → load → frames → done | cancelled | failed
        self.summary: dict | None = None
        self.error: str | None = None
        self._t0 = 0.0
        self._done_at_start = 0

    # -- control ------------------------------------------------------------------------------
    def start(self) -> bool:
        """Begin; returns True when there was nothing left to do (already finished)."""
        from ..worker import client as worker_client
        todo = self.job.prepare()
        self._done_at_start = self.job.done
        self._t0 = time.monotonic()
        if not todo:
            self.summary = self.job.finish(None)
            self.stage = "done"
            return True
        try:
            self.worker = worker_client.get_worker(self.python)
            if self.worker.is_loaded(self.load):
                self._submit_frames()
            else:
                self.rid = self.worker.submit_load(self.load)
                self.stage = "load"
        except AddonError:
            self.job.close()
            self.stage = "failed"
            raise
        return False

    def _submit_frames(self) -> None:
        self.rid = self.worker.submit(self.job.request())
        self.stage = "frames"

    def step(self) -> bool:
        """Handle what the worker sent; True once the run is over (see `stage`, `summary`).

        A worker error or death raises AddonError after keeping the frames done."""
        if self.stage not in ("load", "frames"):
            return True
        try:
            reply = take_reply(self.worker.poll(), self.rid, self.job.on_event)
            if reply is None:
                return False
            check_ok(reply, "on the strip")
            if self.stage == "load":
                self.worker.loaded_with(reply)
                self._submit_frames()
                return False
            self.summary = self.job.finish(reply)
            self.stage = "done"
            return True
        except AddonError as exc:
            self._stop_worker()
            try:
                self.job.ingest_ready()
            finally:
                self.job.close()
            self.stage, self.error = "failed", str(exc)
            raise

    def cancel(self) -> None:
        """Kill the worker now (ESC); keep and close what is done."""
        if self.stage in ("done", "cancelled", "failed"):
            return
        self._stop_worker()
        try:
            self.job.ingest_ready()
        finally:
            self.job.close()
        self.summary = self.job.summary()
        self.stage = "cancelled"

    def _stop_worker(self) -> None:
        from ..worker import client as worker_client
        if self.worker is not None:
            worker_client.forget(self.worker)  # quit, then kill after 0.5 s
            self.worker = None

    # -- progress -----------------------------------------------------------------------------
    def fraction(self) -> float:
        return self.job.done / max(1, self.job.total)

    def eta_seconds(self) -> float | None:
        return self.job.eta_seconds(time.monotonic() - self._t0, self.job.done - self._done_at_start)

    def status(self) -> str:
        job = self.job
        if self.stage == "load":
            return f"UniK3D {job.name}: loading the weights ({job.done}/{job.total} frames done)"
        eta = self.eta_seconds()
        left = f", {eta:.0f} s left" if eta is not None else ""
        return f"UniK3D {job.name}: frame {job.done}/{job.total}{left}"
