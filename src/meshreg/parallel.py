"""Independent pieces of one registration on both cores: a forked helper process beside this one.

The hybrid's repair tries several moves of the fitted body that do not depend on each other (swapped
legs, swapped arms, a forearm at rest ...). Each is ~1,000 small torch operations on a body of a few
thousand vertices, bound by Python and dispatch rather than arithmetic, so torch's second thread barely
helps it: ``meshreg register`` on the demo's scan used 13.7 s of CPU with one thread and took 12.9-13.5 s
wall with two (BENCHMARKS "Session 35"). Two processes of one thread each, taking the moves in turn,
use both cores.

:func:`map_tasks` runs every task at one torch thread wherever it runs, in this process or the helper,
and also where it runs them all here (one core, a caller that asked torch for one thread, a platform
without ``fork``), so a result never depends on how the tasks were shared out. The helper is forked
(it inherits the scan, the model and the caches; nothing is pickled but each task's result) and
takes the next task from a shared counter, so a slow task does not hold up the rest. A task that
raises in the helper raises here; a task whose result cannot be pickled, or that a helper which died
left undone, is done again here.
"""
from __future__ import annotations

import contextlib
import os
import pickle
import sys

_IN_HELPER = False  # True in a forked helper: it runs its tasks itself (no helper of a helper)


def helpers_possible() -> bool:
    """Whether :func:`map_tasks` may fork a helper now: Linux (fork is safe there with torch's
    CPU threads idle), two cores or more, torch allowed more than one thread (a Ray worker or
    ``OMP_NUM_THREADS=1`` asked for one), not already in a helper, and ``MESHREG_WORKERS`` not 1.
    (Not gated on the load: ``/proc/loadavg`` counts this process's own spinning OpenMP threads; beside
    another busy command the helper costs no more than the second torch thread it replaces.)"""
    import torch

    return fork_possible() and torch.get_num_threads() >= 2


@contextlib.contextmanager
def one_thread():
    """torch at one thread inside, as it was after."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def map_tasks(fn, items) -> list:
    """``[fn(x) for x in items]``, every call at one torch thread, shared with a forked helper
    process where :func:`helpers_possible` (two or more items). ``fn``'s results must pickle."""
    items = list(items)
    shared = len(items) >= 2 and helpers_possible()  # before one_thread(): it asks torch's thread count
    with one_thread():
        return _shared(fn, items) if shared else [fn(x) for x in items]


def _shared(fn, items) -> list:
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    counter = ctx.Value("i", 0)
    receive, send = ctx.Pipe(duplex=False)

    def take() -> int:
        with counter.get_lock():
            i = counter.value
            counter.value += 1
        return i

    def helper():
        global _IN_HELPER
        _IN_HELPER = True
        receive.close()
        try:
            done_here = []  # sent at the end: a result larger than the pipe's buffer must not stall the next task
            while (i := take()) < len(items):
                try:
                    done_here.append((i, ("ok", fn(items[i]))))
                except BaseException as exc:  # noqa: BLE001 - raised again in the parent
                    done_here.append((i, ("error", _portable(exc))))
                    break
            for i, out in done_here:
                send.send_bytes(_pickled((i, out), (i, ("redo", None))))
        finally:
            send.close()
            os._exit(0)  # no atexit handlers, no flushing of the parent's buffers twice

    proc = ctx.Process(target=helper, daemon=True)
    proc.start()
    send.close()
    results, done = [None] * len(items), [False] * len(items)
    try:
        while (i := take()) < len(items):
            results[i], done[i] = fn(items[i]), True
        while True:
            try:
                i, (kind, value) = pickle.loads(receive.recv_bytes())
            except EOFError:  # the helper has finished (or died)
                break
            if kind == "error":
                raise value
            if kind == "ok":
                results[i], done[i] = value, True
    finally:
        receive.close()
        if proc.is_alive():
            proc.terminate()
        proc.join()
    for i, ok in enumerate(done):  # what a dead helper left undone
        if not ok:
            results[i] = fn(items[i])
    return results


def fork_possible() -> bool:
    """Whether a process may be forked now (:func:`beside`; and :func:`helpers_possible`, which also asks
    torch): Linux, two cores or more, not already in a helper, ``MESHREG_WORKERS`` not 1. Imports no torch."""
    from meshreg import cpu

    if _IN_HELPER or not sys.platform.startswith("linux") or os.environ.get("MESHREG_WORKERS", "") == "1":
        return False
    return cpu.cores() >= 2


class Beside:
    """``fn(*args)`` computed in a forked process while this one goes on (:func:`beside`); :meth:`result`
    waits for it. Where no process was forked, or it died, or its result would not pickle, the call is
    made here, in :meth:`result`; an exception it raised there is raised here."""

    def __init__(self, fn, args, fork: bool):
        self.fn, self.args, self._proc, self._receive = fn, args, None, None
        if not fork:
            return
        import multiprocessing

        ctx = multiprocessing.get_context("fork")
        self._receive, send = ctx.Pipe(duplex=False)

        def helper():
            global _IN_HELPER
            _IN_HELPER = True
            self._receive.close()
            try:
                try:
                    out = ("ok", fn(*args))
                except BaseException as exc:  # noqa: BLE001 - raised again in the parent
                    out = ("error", _portable(exc))
                send.send_bytes(_pickled(out, ("redo", None)))
            finally:
                send.close()
                os._exit(0)

        self._proc = ctx.Process(target=helper, daemon=True)
        self._proc.start()
        send.close()

    def result(self):
        if self._proc is not None:
            try:
                kind, value = pickle.loads(self._receive.recv_bytes())
            except EOFError:  # the process died before it answered
                kind, value = "redo", None
            finally:
                self._receive.close()
                if self._proc.is_alive():
                    self._proc.terminate()
                self._proc.join()
                self._proc = None
            if kind == "error":
                raise value
            if kind == "ok":
                return value
        return self.fn(*self.args)


def beside(fn, *args) -> Beside:
    """Start ``fn(*args)`` in a forked process where :func:`fork_possible`, to overlap work that
    holds this process's interpreter (an import, a fit) with ``fn``; ``.result()`` collects it.
    ``fn`` must leave torch alone if this process has not imported it: it would then start torch's
    threads in the fork only. Its result must pickle (else it is computed again here)."""
    return Beside(fn, args, fork_possible())


def _pickled(message, instead) -> bytes:
    """``message`` pickled, or ``instead`` where it cannot be (a result that cannot travel: the parent computes it)."""
    try:
        return pickle.dumps(message)
    except Exception:  # noqa: BLE001
        return pickle.dumps(instead)


def _portable(exc: BaseException) -> BaseException:
    """``exc`` if it pickles, else a RuntimeError with its type and message."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001
        return RuntimeError(f"{type(exc).__name__}: {exc}")
