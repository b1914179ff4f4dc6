"""pipeline/core/background.py: one thread, jobs in order, errors surfaced, shutdown waits."""

import threading

import pytest

from pipeline.core.background import Worker


def test_jobs_run_in_order_on_one_thread_and_return_their_values():
    w = Worker("test-worker")
    seen = []

    def job(i):
        seen.append((i, threading.current_thread().name))
        return i * i

    pending = [w.submit(job, i) for i in range(20)]
    assert [p.result() for p in pending] == [i * i for i in range(20)]
    assert [i for i, _ in seen] == list(range(20))
    assert {name for _, name in seen} == {"test-worker"}
    w.shutdown()


def test_a_failing_job_raises_at_result_and_the_next_still_runs():
    w = Worker("test-worker")

    def bad():
        raise KeyError("boom")

    p1, p2 = w.submit(bad), w.submit(lambda: "after")
    with pytest.raises(KeyError, match="boom"):
        p1.result()
    assert p2.result() == "after"
    w.shutdown()


def test_shutdown_lets_queued_jobs_finish_and_refuses_new_ones():
    w = Worker("test-worker")
    gate, done = threading.Event(), []
    w.submit(gate.wait)
    pending = [w.submit(done.append, i) for i in range(5)]
    gate.set()
    w.shutdown(wait=True)
    assert done == list(range(5)) and all(p.done() for p in pending)
    with pytest.raises(RuntimeError):
        w.submit(done.append, 9)


def test_no_thread_until_the_first_job():
    before = threading.active_count()
    w = Worker("test-idle")
    assert threading.active_count() == before
    w.shutdown()
