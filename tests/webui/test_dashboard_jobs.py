"""The dashboard's training-job and round lines: a failed job says why, rounds are named by index and id."""

from __future__ import annotations

from types import SimpleNamespace

from storage.framestore import FrameStore
from storage.repositories import experiments, job_queue
from tests.webui.history import build_history


def _fail_jobs(db, experiment_id: int, error: str) -> list[int]:
    """Claim every queued job of the experiment and fail it with ``error``, as a worker does."""
    failed = []
    with db.session() as s:
        while (job := job_queue.claim_next(s, "worker-test")) is not None:
            job_queue.fail(s, job.id, "worker-test", error=error)
            failed.append(job.id)
    return failed


def test_a_failed_job_shows_its_error_and_its_round_by_index_and_id(sqlite_db, tmp_path):
    import viser

    from webui.dashboard import DashboardView
    from webui.live import free_port

    h = build_history(sqlite_db)
    with sqlite_db.session() as s:
        rounds = {r.id: r.index for r in experiments.get_experiment(s, h.experiment_id).rounds}
    error = "RuntimeError: <CUDA> out of memory\n  while training step 12 " + "x" * 1000
    failed = _fail_jobs(sqlite_db, h.experiment_id, error)
    assert failed, "closing the rounds queued training jobs"
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        view = DashboardView(SimpleNamespace(gui=server.gui), sqlite_db, FrameStore(tmp_path / "frames"))
        view.refresh(force=True)
        lines = view.bars.content.split("\n\n")
        with sqlite_db.session() as s:
            from storage.repositories import jobs

            by_id = {j.id: j for j in jobs.list_jobs(s, experiment_id=h.experiment_id, offset=0, limit=500).items}
        # round 0's job was trained (tests/webui/history.py); round 1's was still queued, and failed
        assert by_id[h.job_id].status == "succeeded" and h.round1_job_id in failed
        for job_id in failed:
            rnd = by_id[job_id].round_id
            where = f" · round {rounds[rnd]} (id {rnd})" if rnd is not None else ""
            line = next(line for line in lines if line.startswith(f"job {job_id}{where}: failed"))
            assert "· error: RuntimeError: &lt;CUDA&gt; out of memory while training step 12 xxx" in line, line
            assert "<CUDA>" not in line and len(line) < 500, line  # escaped, and cut to a readable length
        for rid, index in rounds.items():
            assert f"round {index} (id {rid}) · " in view.overview.content, view.overview.content
    finally:
        server.stop()


def test_a_failed_job_with_no_recorded_error_says_so():
    from rac_core.vocabulary import JobStatus
    from webui.dashboard import job_line

    job = SimpleNamespace(id=4, round_id=9, status=JobStatus.FAILED, progress={}, error=None)
    assert job_line(job, {9: 2}) == "job 4 · round 2 (id 9): failed · error: no error was recorded"
    ok = SimpleNamespace(id=5, round_id=None, status=JobStatus.SUCCEEDED, progress={"step": 10}, error=None)
    assert job_line(ok, {}) == "job 5: succeeded step 10"
