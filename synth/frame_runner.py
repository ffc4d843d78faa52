"""An in-process stand-in for the worker's `predict_frames` (tests and benchmarks only)."""
from __future__ import annotations

from typing import Callable

from unik3d_blender.video.shot import Cancelled, Runner


def threaded_runner(predict_frames: Callable[[dict, Callable[[dict], None]], dict]) -> Runner:
    """A runner around an in-process `predict_frames(request, emit) -> reply` (tests, benchmarks).

    It runs in a thread, like the worker process runs beside Blender, and its events are handed
    to `on_event` on the calling (main) thread, so bpy is only ever touched from there. When
    `on_event` raises (cancel), the thread is stopped at its next event and the error re-raised;
    when the work raises Cancelled, so does the runner.
    """
    import queue
    import threading

    def runner(request: dict, on_event: Callable[[dict], None]) -> dict:
        q: queue.Queue = queue.Queue()
        stop = threading.Event()
        request = dict(request, id=request.get("id", 1))

        def emit(msg: dict) -> None:
            if stop.is_set():
                raise Cancelled()
            q.put(("event", msg))

        def work() -> None:
            try:
                q.put(("reply", predict_frames(request, emit)))
            except Cancelled:
                q.put(("cancel", None))
            except Exception as exc:  # a worker answers errors with ok: false
                q.put(("reply", {"id": request["id"], "ok": False, "error": str(exc)}))

        thread = threading.Thread(target=work, name="unik3d-frames", daemon=True)
        thread.start()
        try:
            while True:
                kind, msg = q.get()
                if kind == "reply":
                    return msg
                if kind == "cancel":  # the work itself stopped (a simulated kill)
                    raise Cancelled()
                on_event(msg)
        finally:
            stop.set()
            thread.join()

    return runner
