"""The collector on the control thread's schedule: no automatic pass in any other thread while a loop
runs; the due generations collected by the caller when the slack allows; the collector restored after."""
from __future__ import annotations

import gc
import threading

import pytest

from runtime.gc_schedule import MIN_SLACK_S, TickGc


def _cycles(n: int) -> None:
    for _ in range(n):
        a: list = []
        a.append(a)  # a reference cycle: only the collector frees it


@pytest.fixture
def collections_by_thread():
    seen: list[tuple[int, int]] = []  # (generation, thread id) of every pass

    def on_gc(phase: str, info: dict) -> None:
        if phase == "start":
            seen.append((info["generation"], threading.get_ident()))

    gc.callbacks.append(on_gc)
    yield seen
    gc.callbacks.remove(on_gc)


def test_other_threads_never_collect_and_the_owner_collects_what_is_due(collections_by_thread) -> None:
    assert gc.isenabled()
    owner = TickGc()
    try:
        worker = threading.Thread(target=_cycles, args=(20 * owner.thresholds[0],))
        worker.start()
        worker.join()
        assert collections_by_thread == []  # 20 thresholds' worth of allocations, and no pass in the worker
        assert owner.due() == 0
        before = gc.get_count()[1]
        owner.collect_due(slack_s=0.015)
        assert collections_by_thread == [(0, threading.get_ident())] and owner.collections == [1, 0, 0]
        assert gc.get_count()[1] == before + 1 and owner.due() is None  # generation 1 advances as CPython's
    finally:
        owner.close()
    assert gc.isenabled()


def test_an_older_generation_is_collected_once_its_count_is_due(collections_by_thread) -> None:
    owner = TickGc()
    try:
        for _ in range(3 * owner.thresholds[1]):
            _cycles(owner.thresholds[0] + 1)
            owner.collect_due(slack_s=1.0)
        assert owner.collections[1] >= 1 and (1, threading.get_ident()) in collections_by_thread
    finally:
        owner.close()


def test_no_pass_without_slack_and_a_disabled_collector_stays_disabled() -> None:
    gc.disable()
    try:
        owner = TickGc()
        _cycles(owner.thresholds[0] + 1)
        owner.collect_due(slack_s=MIN_SLACK_S / 2)  # the next deadline is too close: later
        assert owner.collections == [0, 0, 0] and owner.skipped_for_slack == 1 and owner.due() == 0
        owner.close()
        assert not gc.isenabled()
    finally:
        gc.enable()
