"""Single key presses from the terminal, delivered through a queue (tests put keys in it)."""

from __future__ import annotations

import os
import queue
import select
import sys
import threading


class KeyReader:
    """``get()`` returns the next key or None. ``start()`` reads a TTY stdin without Enter."""

    def __init__(self) -> None:
        self.queue: queue.Queue[str] = queue.Queue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def put(self, key: str) -> None:
        self.queue.put(key)

    def get(self) -> str | None:
        try:
            return self.queue.get_nowait()
        except queue.Empty:
            return None

    def start(self) -> bool:
        """Read stdin in cbreak mode on a thread; False (and nothing started) if it is not a TTY."""
        if not sys.stdin.isatty():
            return False
        self._thread = threading.Thread(target=self._read, name="keys", daemon=True)
        self._thread.start()
        return True

    def _read(self) -> None:
        import termios
        import tty

        fd = sys.stdin.fileno()
        saved = termios.tcgetattr(fd)
        try:
            tty.setcbreak(fd)
            while not self._stop.is_set():
                ready, _, _ = select.select([fd], [], [], 0.1)
                if ready:
                    ch = os.read(fd, 1).decode(errors="ignore")
                    if ch:
                        self.queue.put(ch)
        finally:
            termios.tcsetattr(fd, termios.TCSADRAIN, saved)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
