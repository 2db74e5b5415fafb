"""Data parallelism under torchrun (``training.distributed``): gloo ranks on loopback, as CI runs them."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from drivers.zenoh_link import free_port


def _loopback_env() -> dict:
    return {**os.environ, "GLOO_SOCKET_IFNAME": "lo", "OMP_NUM_THREADS": "1"}


def test_two_ranks_make_the_update_one_process_makes_on_the_whole_batch(monkeypatch):
    from training.ddp_check import check

    monkeypatch.setenv("GLOO_SOCKET_IFNAME", "lo")
    r = check(2)
    assert r["max_diff_between_ranks"] == 0.0 and r["sync_error"] == "", r  # the same averaged step, bit for bit
    assert r["max_diff_to_one_process"] < 1e-5, r
    # a rank gone astray is caught by the check every training loop runs after its updates
    r = check(2, perturb_rank=1)
    assert r["max_diff_between_ranks"] > 0 and "rank 1's parameters differ from rank 0's (actor)" in r["sync_error"], r


def _torchrun(*args: str, nproc: int = 2) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc-per-node", str(nproc),
                           "--master-addr", "127.0.0.1", "--master-port", str(free_port()), "-m", "training.cli", *args],
                          capture_output=True, text=True, timeout=600, env=_loopback_env())


def _train(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "training.cli", *args], capture_output=True, text=True, timeout=600,
                          env=_loopback_env())


@pytest.fixture(scope="module")
def teacher_on_two_ranks_then_one(tmp_path_factory):
    """A smoke teacher trained by 2 ranks, then resumed by one process."""
    out = tmp_path_factory.mktemp("ddp") / "teacher"
    first = _torchrun("teacher", "--preset", "smoke", "--out", str(out), "--iterations", "2", "--nthread", "1")
    iter_after_first = torch.load(out / "latest.pt", weights_only=False)["iter"] if first.returncode == 0 else None
    second = _train("teacher", "--preset", "smoke", "--out", str(out), "--resume", "--iterations", "3", "--nthread", "1")
    return out, first, iter_after_first, second


@pytest.mark.slow
def test_the_teacher_trains_on_two_ranks_and_resumes_on_one(teacher_on_two_ranks_then_one):
    out, first, iter_after_first, second = teacher_on_two_ranks_then_one
    assert first.returncode == 0, first.stderr[-3000:]
    assert iter_after_first == 2 and json.loads((out / "config.json").read_text())["world_size"] == 1
    assert second.returncode == 0, second.stderr[-3000:]
    ckpt = torch.load(out / "latest.pt", weights_only=False)
    assert ckpt["iter"] == 3 and "discriminator_state_dict" in ckpt  # the AMP discriminator came along
    assert not list(out.glob("*.tmp"))


@pytest.mark.slow
def test_the_student_trains_both_stages_on_two_ranks_and_resumes_on_one(teacher_on_two_ranks_then_one):
    teacher = teacher_on_two_ranks_then_one[0] / "latest.pt"
    out = teacher.parent.parent / "student"
    proc = _torchrun("student", "--teacher", str(teacher), "--preset", "smoke", "--out", str(out), "--nthread", "1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    provenance = json.loads((out / "provenance.json").read_text())
    assert provenance["stage1_rounds"] == 2 and provenance["stage2_iterations"] == 2
    proc = _train("student", "--teacher", str(teacher), "--preset", "smoke", "--out", str(out), "--nthread", "1",
                  "--dagger-rounds", "3", "--ppo-iterations", "3")
    assert proc.returncode == 0, proc.stderr[-3000:]
    provenance = json.loads((out / "provenance.json").read_text())
    assert provenance["stage1_rounds"] == 3 and provenance["stage2_iterations"] == 3
    from policy.export import load_policy

    assert load_policy(out / "student.pt").provenance["stage2_iterations"] == 3
