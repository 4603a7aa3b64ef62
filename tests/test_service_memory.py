"""The service gives freed heap back after a job, and the soak bench's memory figure is robust
to the swing of a single sample (issue 12: memory growth <= 20 MB over a 500-job soak)."""

import platform
import threading

import pytest

from cell.bench.soak import memory_growth, rss_mb
from cell.service.executor import release_free_heap


def _glibc() -> bool:
    return platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"


@pytest.mark.skipif(not _glibc(), reason="malloc_trim is glibc's")
def test_release_free_heap_returns_memory_a_worker_thread_freed():
    # A worker thread allocates 50 MB in blocks below glibc's mmap threshold and frees all but
    # the last one: the freed pages stay in that thread's arena (the resident size does not
    # drop) until the heap is trimmed.
    keep = []

    def job():
        blocks = [bytearray(64 * 1024) for _ in range(800)]
        keep.append(blocks[-1])  # pins the top of the heap, as a live object does

    t = threading.Thread(target=job)
    t.start()
    t.join()
    before = rss_mb()
    assert release_free_heap() is True
    after = rss_mb()
    assert before - after > 30.0, (before, after)
    assert len(keep) == 1


def test_release_free_heap_is_a_no_op_without_malloc_trim(monkeypatch):
    from cell.service import executor

    monkeypatch.setattr(executor, "_MALLOC_TRIM", None)
    assert executor.release_free_heap() is False


def test_memory_growth_uses_window_medians_not_one_sample():
    # a flat service whose per-job sample swings by 25 MB (a job's last buffers freed or not)
    flat = [480.0 + (25.0 if i % 3 == 0 else 0.0) for i in range(100)]
    out = memory_growth(flat, 20, rss0=505.0, rss1=480.0)
    assert out["memory_growth_mb"] == 0.0  # the single-sample difference would say -25
    assert out["rss_mb"]["max"] == 505.0
    # a real leak of 0.5 MB per job shows in full: 80 jobs between the window centres
    leak = [400.0 + 0.5 * i for i in range(100)]
    assert memory_growth(leak, 20, 400.0, 449.5)["memory_growth_mb"] == pytest.approx(40.0)
    # too few samples for two windows: end minus start
    assert memory_growth(leak[:30], 20, 400.0, 414.5)["memory_growth_mb"] == 14.5
    assert memory_growth([], 20, None, None)["memory_growth_mb"] is None



def test_zenoh_sessions_have_no_shared_memory_pool():
    # Each session's 16 MB /dev/shm pool became resident page by page: the soak's +32 MB.
    import json

    from cell.config import CELL_YAML
    from cell.configs import load_all
    from cell.service.zconf import client_zenoh_config, service_zenoh_config

    cfg = load_all(CELL_YAML).cell
    assert cfg.bus.shared_memory is False
    svc = service_zenoh_config(cfg.cell_id, cfg.bus, cfg.auth, listen="tcp/127.0.0.1:0")
    assert json.loads(svc.get_json("transport/shared_memory/enabled")) is False
    cli = client_zenoh_config("tcp/127.0.0.1:7447")
    assert json.loads(cli.get_json("transport/shared_memory/enabled")) is False
    on = client_zenoh_config("tcp/127.0.0.1:7447", shared_memory=True)
    assert json.loads(on.get_json("transport/shared_memory/enabled")) is True


def test_back_to_back_jobs_keep_their_heap_and_an_idle_cell_gives_it_back(tmp_path, monkeypatch):
    # A trim right after each job gave the pages back only for the next job to fault them in
    # again (on the sim cell ~7 k page faults, ~0.2 s of system CPU a job, some of them in the
    # compute stages). Queued jobs now run on the held heap; it is given back once the cell has
    # idled for jobs.release_heap_idle_s, by the executor thread with no job running.
    import dataclasses
    import sys
    import time
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from safety_helpers import QuickStages, cell_sections

    from cell.service import executor
    from cell.service.store import Store

    jobs, control, store_cfg = cell_sections(initial_owner="mes")
    jobs = dataclasses.replace(jobs, release_heap_after_job=True, release_heap_idle_s=2.0)
    ex = executor.JobExecutor(QuickStages(motion_s=0.02, compute_s=0.01), Store(tmp_path / "cell.db", store_cfg),
                              lambda k, p: None, jobs, control=control)
    trims = []  # (thread, the job running then)
    monkeypatch.setattr(executor, "release_free_heap",
                        lambda: trims.append((threading.current_thread().name, ex._running)) or True)
    ex.start()
    try:
        ex.take_control_and_start("mes")
        ids = ("a", "b", "c")
        for j in ids:
            ex.submit({"object": "part", "demo": {"kind": "contact", "object": "part"}, "job": j}, "mes")
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and any(ex.job_status(j)["status"] != "succeeded" for j in ids):
            time.sleep(0.01)
        assert [ex.job_status(j)["status"] for j in ids] == ["succeeded"] * 3
        assert trims == []  # nothing given back between the queued jobs (nor yet after the last)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not trims:
            time.sleep(0.05)
        time.sleep(0.2)
        assert trims == [("cell-executor", None)]  # once, idle, by the executor
    finally:
        ex.close()
