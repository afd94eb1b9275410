"""One exception type for every problem the user can fix (bad file, bad option).

The CLI turns a :class:`MeshregError` into one line on stderr and exit code 2.
"""


class MeshregError(ValueError):
    """An error in the user's input, with a message fit to print as one line."""


class Deadline:
    """A wall-clock budget checked between stages and NICP iterations (``--max-seconds``).

    ``check`` raises :class:`MeshregError` once the budget is spent, so the run stops before
    anything is written. ``seconds=None`` never expires.
    """

    def __init__(self, seconds: float | None = None):
        import time

        if seconds is not None and not seconds > 0:
            raise MeshregError(f"--max-seconds must be a positive number; got {seconds}")
        self.seconds = seconds
        self._clock = time.perf_counter
        self.start = self._clock()

    def check(self, stage: str) -> None:
        if self.seconds is None:
            return
        elapsed = self._clock() - self.start
        if elapsed > self.seconds:
            raise MeshregError(f"stopped during {stage}: --max-seconds {self.seconds:g} reached after {elapsed:.1f} s; nothing was written")
