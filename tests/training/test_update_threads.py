"""The update's torch threads follow the load other processes put on the machine."""
from __future__ import annotations

import subprocess
import sys
import time

import pytest
import torch

from training.update_threads import LoadAwareUpdateThreads, free_cores


@pytest.mark.parametrize("others, cores, free", [(0.0, 2, 2), (0.2, 2, 2), (0.5, 2, 1), (1.0, 2, 1), (3.0, 2, 1),
                                                  (1.5, 8, 6), (0.0, 1, 1)])
def test_a_core_counts_as_free_only_when_others_leave_most_of_it(others, cores, free):
    assert free_cores(others, cores) == free


def test_a_busy_process_beside_the_training_is_measured_and_leaves_the_update_fewer_threads():
    threads = LoadAwareUpdateThreads(most=64)
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        threads._mark()
        time.sleep(1.5)
        busy = threads.others_busy_cores()
        chosen = threads.choose()
    finally:
        hog.kill()
        hog.wait()
    assert busy >= 0.7  # the hog's core (this process slept: none of it is ours)
    assert chosen <= threads.cores - 1 or threads.cores == 1


def test_the_update_runs_at_the_chosen_threads_and_the_collection_after_it_at_its_own():
    class Algorithm:
        seen: list[int] = []

        def update(self) -> dict:
            self.seen.append(torch.get_num_threads())
            return {"loss": 0.0}

    class IdleMachine(LoadAwareUpdateThreads):
        def others_busy_cores(self) -> float:
            return 0.0

    before = torch.get_num_threads()
    try:
        alg = Algorithm()
        threads = LoadAwareUpdateThreads(most=1, collect_threads=1).install(alg)
        assert alg.update() == {"loss": 0.0}
        assert Algorithm.seen == [1] and threads.history == [1] and torch.get_num_threads() == 1
        idle = IdleMachine(most=2, collect_threads=1).install(alg := Algorithm())
        alg.update()
        assert Algorithm.seen[-1] == idle.history[-1] == min(2, idle.cores) and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_thread_counts_below_one_are_refused():
    with pytest.raises(ValueError, match=">= 1"):
        LoadAwareUpdateThreads(most=0)
