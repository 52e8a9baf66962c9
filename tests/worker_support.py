"""Objects for `WorkerProcess` tests, importable in the spawned child (tests/ is on its sys.path)."""

from __future__ import annotations

import os
import time


class Echo:
    """Answers with what it is given, raises on request, or exits the process."""

    def __init__(self, tag: str = "echo") -> None:
        self.tag = tag
        self.calls = 0

    def echo(self, value):
        self.calls += 1
        return self.tag, self.calls, value

    def big(self, n: int) -> bytes:
        return b"x" * n  # larger than a pipe's buffer

    def fail(self, message: str):
        raise ValueError(message)

    def pid(self) -> int:
        return os.getpid()

    def die(self) -> None:
        os._exit(3)

    def hang(self, seconds: float) -> None:
        time.sleep(seconds)  # a child that is alive but does not answer


def missing_weights():
    raise FileNotFoundError("expert weights not found at /nowhere/expert.pt")
