"""Episodes: filters and pagination, curation with a reason, and the frames download."""

from __future__ import annotations

import io
import json
import zipfile

import pyarrow.parquet as pq
import pytest

from rac_core.vocabulary import Outcome


def test_filters_and_pagination(operator, world):
    exp_a = world.experiment()
    round_a = world.collecting_round(exp_a, index=1)
    ok = [world.episode(round_id=round_a) for _ in range(3)]
    failed = world.episode(round_id=round_a, outcome=Outcome.FAILURE, human_frames=0)
    recording = world.episode(round_id=round_a, finished=False)
    other = world.episode()

    everything = operator.get("/episodes").json()
    assert everything["total"] == 6 and [e["id"] for e in everything["items"]] == sorted([*ok, failed, recording, other])
    assert {e["id"] for e in operator.get("/episodes", params={"experiment_id": exp_a}).json()["items"]} == {
        *ok, failed, recording
    }
    assert [e["id"] for e in operator.get("/episodes", params={"outcome": "failure"}).json()["items"]] == [failed]
    assert [e["id"] for e in operator.get("/episodes", params={"status": "recording"}).json()["items"]] == [recording]
    assert {e["id"] for e in operator.get("/episodes", params={"intervened": "false"}).json()["items"]} == {
        failed, recording
    }
    assert operator.get("/episodes", params={"round_id": round_a, "mode": "demo"}).json()["total"] == 0

    page = operator.get("/episodes", params={"experiment_id": exp_a, "offset": 1, "limit": 2}).json()
    assert (page["total"], page["offset"], page["limit"]) == (5, 1, 2)
    assert [e["id"] for e in page["items"]] == ok[1:3]
    assert operator.get("/episodes", params={"offset": 10}).json()["items"] == []


@pytest.mark.parametrize(
    ("params", "field"),
    [({"limit": 501}, "limit"), ({"limit": 0}, "limit"), ({"offset": -1}, "offset"), ({"status": "done"}, "status")],
)
def test_bad_list_parameters_are_422(operator, params, field):
    r = operator.get("/episodes", params=params)
    assert r.status_code == 422 and f"query.{field}" in r.json()["message"]


def test_episode_detail_and_404(operator, world):
    episode_id = world.episode(length=120, human_frames=30)
    ep = operator.get(f"/episodes/{episode_id}").json()
    assert (ep["status"], ep["length"], ep["human_frames"], ep["intervened"], ep["seed"]) == (
        "complete", 120, 30, True, 7
    )
    assert operator.get("/episodes/4040").status_code == 404


def test_episodes_show_their_furthest_milestone(operator, world):
    from storage.repositories import budget

    untracked = world.episode()
    tracked = world.episode(finished=False)
    with world.db.session() as s:
        budget.finish_episode(s, tracked, outcome=Outcome.FAILURE, progress=1, length=80, human_frames=20,
                              intervened=True, milestone=8)
    assert operator.get(f"/episodes/{tracked}").json()["milestone"] == 8
    assert operator.get(f"/episodes/{untracked}").json()["milestone"] is None
    listed = {e["id"]: e["milestone"] for e in operator.get("/episodes").json()["items"]}
    assert listed == {untracked: None, tracked: 8}


def test_exclude_with_reason_then_include_again(supervisor, operator, world):
    episode_id = world.episode()
    empty = supervisor.post(f"/episodes/{episode_id}/exclude", json={"reason": "   "})
    assert empty.status_code == 422 and "body.reason" in empty.json()["message"]
    assert supervisor.post(f"/episodes/{episode_id}/exclude", json={}).status_code == 422
    assert operator.post(f"/episodes/{episode_id}/exclude", json={"reason": "x"}).status_code == 403

    r = supervisor.post(f"/episodes/{episode_id}/exclude", json={"reason": "camera occluded"})
    assert r.status_code == 200 and (r.json()["excluded"], r.json()["exclude_reason"]) == (True, "camera occluded")
    assert operator.get("/episodes", params={"excluded": "true"}).json()["total"] == 1
    twice = supervisor.post(f"/episodes/{episode_id}/exclude", json={"reason": "again"})
    assert twice.status_code == 409 and "already excluded" in twice.json()["message"]

    back = supervisor.post(f"/episodes/{episode_id}/include")
    assert back.status_code == 200 and (back.json()["excluded"], back.json()["exclude_reason"]) == (False, None)
    assert supervisor.post(f"/episodes/{episode_id}/include").status_code == 409
    assert supervisor.post("/episodes/999/include").status_code == 404


def test_frames_download_is_a_zip_of_the_committed_frames(operator, world, app):
    episode_id = world.episode()
    world.frames(app.state.frames, episode_id, n=7)
    r = operator.get(f"/episodes/{episode_id}/frames")
    assert r.status_code == 200
    assert r.headers["content-type"] == "application/zip"
    assert f"episode_{episode_id}.zip" in r.headers["content-disposition"]
    assert int(r.headers["content-length"]) == len(r.content)
    with zipfile.ZipFile(io.BytesIO(r.content)) as zf:
        manifest = json.loads(zf.read("manifest.json"))
        assert manifest["episode_id"] == episode_id and manifest["num_frames"] == 7
        table = pq.read_table(io.BytesIO(zf.read("frames.parquet")))
        assert table.column("frame_index").to_pylist() == list(range(7))
        assert table.column("actor").to_pylist() == ["policy", "policy"] + ["human"] * 5
        jpgs = sorted(n for n in zf.namelist() if n.startswith("cameras/overhead/"))
        assert jpgs == sorted(f"cameras/overhead/{i}.jpg" for i in (0, 2, 4, 6))
        assert zf.read(jpgs[0])[:2] == b"\xff\xd8"  # JPEG start-of-image marker


def test_frames_of_an_episode_without_frames_or_unknown_are_404(operator, world):
    episode_id = world.episode()
    r = operator.get(f"/episodes/{episode_id}/frames")
    assert r.status_code == 404 and "no committed frames" in r.json()["message"]
    assert operator.get("/episodes/31337/frames").status_code == 404
