"""meshreg.parallel: independent tasks shared with a forked helper, each at one torch thread."""
import os

import numpy as np
import pytest
import torch

from meshreg import parallel
from meshreg.errors import MeshregError

needs_helper = pytest.mark.skipif(not parallel.helpers_possible(), reason="no helper here (one core, one torch thread or not Linux)")


def _square_with_threads(x):
    return x * x, torch.get_num_threads(), os.getpid()


def test_results_in_order_each_at_one_thread_and_threads_restored():
    before = torch.get_num_threads()
    out = parallel.map_tasks(_square_with_threads, range(7))
    assert [o[0] for o in out] == [x * x for x in range(7)]
    assert {o[1] for o in out} == {1}
    assert torch.get_num_threads() == before


@needs_helper
def test_the_helper_takes_a_share():
    import time

    def slow(x):
        time.sleep(0.05)
        return os.getpid(), np.full(200_000, x)  # 1.6 MB: larger than a pipe's buffer

    out = parallel.map_tasks(slow, range(6))
    pids = [pid for pid, _ in out]
    assert os.getpid() in pids and len(set(pids)) == 2
    assert all((a == x).all() for x, (_, a) in enumerate(out))


def test_one_worker_when_asked(monkeypatch):
    monkeypatch.setenv("MESHREG_WORKERS", "1")
    assert not parallel.helpers_possible()
    assert {pid for *_, pid in parallel.map_tasks(_square_with_threads, range(4))} == {os.getpid()}


@needs_helper
def test_a_task_that_raises_in_the_helper_raises_here():
    import time

    parent = os.getpid()

    def task(x):
        time.sleep(0.05)
        if os.getpid() != parent:
            raise MeshregError(f"bad item {x}")
        return x

    with pytest.raises(MeshregError, match="bad item"):
        parallel.map_tasks(task, range(6))


def test_a_task_that_raises_here_raises():
    def task(x):
        if x == 0:
            raise MeshregError("first item")
        return x

    with pytest.raises(MeshregError, match="first item"):
        parallel.map_tasks(task, range(4))


@needs_helper
def test_what_a_dead_helper_left_is_done_here():
    import time

    parent = os.getpid()

    def task(x):
        time.sleep(0.02)
        if os.getpid() != parent:
            os._exit(3)  # the helper dies without a word
        return x + 1

    assert parallel.map_tasks(task, range(5)) == [1, 2, 3, 4, 5]


@needs_helper
def test_a_result_that_cannot_travel_is_computed_here():
    import threading
    import time

    def task(x):
        time.sleep(0.05)
        return threading.Lock(), os.getpid()  # a lock cannot be pickled

    out = parallel.map_tasks(task, range(6))
    assert {pid for _, pid in out} == {os.getpid()}



def _pid_and(x):
    return os.getpid(), x


def test_beside_computes_in_a_fork_where_it_may():
    got = parallel.beside(_pid_and, np.arange(300_000))  # 2.4 MB back: larger than a pipe's buffer
    pid, a = got.result()
    assert (a == np.arange(300_000)).all()
    assert (pid != os.getpid()) == parallel.fork_possible()


def test_beside_raises_here_what_it_raised_there():
    def bad():
        raise MeshregError("scan.ply: the file holds no geometry")

    with pytest.raises(MeshregError, match="holds no geometry"):
        parallel.beside(bad).result()


def test_beside_without_a_fork_and_with_what_cannot_travel(monkeypatch):
    import threading

    out = parallel.beside(lambda: (threading.Lock(), os.getpid())).result()  # a lock cannot be pickled
    assert out[1] == os.getpid()
    monkeypatch.setenv("MESHREG_WORKERS", "1")
    assert not parallel.fork_possible()
    assert parallel.beside(_pid_and, 3).result() == (os.getpid(), 3)


def test_beside_when_the_fork_dies():
    parent = os.getpid()

    def task():
        if os.getpid() != parent:
            os._exit(3)
        return "here"

    assert parallel.beside(task).result() == "here"
