"""What the long-running commands' shells share: stopping on signals, and image sizes as flags take them."""

from __future__ import annotations

import signal
import threading


def image_size(resolution: str, flag: str) -> tuple[int, int]:
    """WIDTHxHEIGHT, as `flag` takes it, in px."""
    try:
        width, height = (int(v) for v in resolution.lower().split("x"))
    except ValueError:
        raise ValueError(f"{flag} {resolution!r}: expected WIDTHxHEIGHT, e.g. 640x360") from None
    if width < 16 or height < 16:
        raise ValueError(f"{flag} {resolution!r}: at least 16x16 px")
    return width, height


def stop_on_signals(stop: threading.Event):
    """Ctrl-C and SIGTERM set `stop`; a second Ctrl-C interrupts at once. Returns the undo."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handle(signum, frame):
        if stop.is_set() and signum == signal.SIGINT:
            raise KeyboardInterrupt
        stop.set()

    previous = {s: signal.signal(s, handle) for s in (signal.SIGINT, signal.SIGTERM)}
    return lambda: [signal.signal(s, h) for s, h in previous.items()]
