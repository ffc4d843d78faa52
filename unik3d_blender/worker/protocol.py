"""The worker protocol as the add-on speaks it (docs/ARCHITECTURE.md, "Worker protocol"): what a
worker must have loaded (`LoadSettings`), picking a request's reply out of what the worker sent
(`take_reply`, the one loop every caller shares) and the one-line description of its hello.
No bpy, no torch."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable

from ..errors import AddonError


@dataclass(frozen=True)
class LoadSettings:
    """The weights a worker loads and how it runs them: one value from the options (or the
    preferences) through the client, the strip run and the job."""
    weights: str | None = None          # file, folder or hub id; None = the bundled model
    device: str = "cpu"
    allow_network: bool = False         # hub downloads
    precision: str = "exact"            # exact | fast

    def request(self) -> dict:
        """The worker's `load` request."""
        return {"cmd": "load", "weights": self.weights, "device": self.device,
                "allow_network": bool(self.allow_network), "precision": self.precision}


def take_reply(messages: Iterable[dict], rid: int | None,
               on_event: Callable[[dict], None] | None = None) -> dict | None:
    """The reply to request `rid` among `messages` (what `Worker.poll` returned, in order),
    after passing that request's events to `on_event`; None while it has not come. Messages for
    other requests are skipped. A worker that died raises AddonError with its last words."""
    for msg in messages:
        if msg.get("dead"):
            raise AddonError(msg.get("error") or "the UniK3D worker stopped")
        if msg.get("id") != rid:
            continue
        if "event" in msg:
            if on_event is not None:
                on_event(msg)
            continue
        return msg
    return None


def check_ok(reply: dict, doing: str) -> dict:
    """`reply` when it says ok, else AddonError with the worker's one-line error."""
    if not reply.get("ok"):
        raise AddonError(reply.get("error") or f"the UniK3D worker failed {doing}")
    return reply


def describe_hello(hello: dict) -> str:
    """"Python 3.11.7, torch 2.13.0, devices: cpu" for a worker's hello reply."""
    devices = ", ".join(hello.get("devices") or []) or "none"
    return f"Python {hello.get('python', '?')}, torch {hello.get('torch', '?')}, devices: {devices}"
