"""Segments: labelling rules (ranges, overlaps, who decided) and the operator's station rule."""

from __future__ import annotations

import pytest

from rac_core.vocabulary import Role


def test_operator_labels_an_episode_of_their_station(operator, world):
    episode_id = world.episode(length=100)
    rec = operator.post(f"/episodes/{episode_id}/segments", json={"kind": "recovery", "first_frame": 40, "last_frame": 69})
    assert rec.status_code == 201
    assert (rec.json()["labeled_by"], rec.json()["kind"]) == ("operator", "recovery")
    cor = operator.post(f"/episodes/{episode_id}/segments", json={"kind": "correction", "first_frame": 70, "last_frame": 99})
    assert cor.status_code == 201
    listed = operator.get(f"/episodes/{episode_id}/segments").json()
    assert [(s["kind"], s["first_frame"], s["last_frame"]) for s in listed["items"]] == [
        ("recovery", 40, 69),
        ("correction", 70, 99),
    ]
    moved = operator.patch(f"/segments/{rec.json()['id']}", json={"first_frame": 35, "score": 0.5})
    assert moved.status_code == 200 and (moved.json()["first_frame"], moved.json()["score"]) == (35, 0.5)
    assert operator.delete(f"/segments/{cor.json()['id']}").status_code == 204
    assert operator.get(f"/segments/{cor.json()['id']}").status_code == 404


def test_the_documented_update_applies_to_the_documented_segment(openapi_doc, supervisor, world):
    # /docs offers these two bodies; the update used to move the start to 181, past the end (180),
    # and got a 422 (schemathesis ST202 sent one example after the other)
    schemas = openapi_doc["components"]["schemas"]
    episode_id = world.episode(length=400)
    created = supervisor.post(f"/episodes/{episode_id}/segments", json=schemas["SegmentCreate"]["examples"][0])
    assert created.status_code == 201, created.text
    updated = supervisor.patch(f"/segments/{created.json()['id']}", json=schemas["SegmentUpdate"]["examples"][0])
    assert updated.status_code == 200, updated.text
    assert updated.json()["first_frame"] <= updated.json()["last_frame"] == created.json()["last_frame"]


def test_operator_of_another_station_may_read_but_not_label(api, operator, world, supervisor):
    other_user = world.user(Role.OPERATOR)
    episode_id = world.episode(station_id=world.station(operator_id=other_user))
    body = {"kind": "recovery", "first_frame": 0, "last_frame": 5}
    r = operator.post(f"/episodes/{episode_id}/segments", json=body)
    assert r.status_code == 403 and "not the operator" in r.json()["message"]
    seg = supervisor.post(f"/episodes/{episode_id}/segments", json=body).json()
    assert operator.patch(f"/segments/{seg['id']}", json={"kind": "correction"}).status_code == 403
    assert operator.delete(f"/segments/{seg['id']}").status_code == 403
    assert operator.get(f"/segments/{seg['id']}").status_code == 200
    _, token = world.token(other_user)
    assert api.as_(token).patch(f"/segments/{seg['id']}", json={"kind": "correction"}).status_code == 200


def test_unassigned_station_means_only_supervisors_label(operator, supervisor, world):
    episode_id = world.episode(station_id=world.station())
    body = {"kind": "demo", "first_frame": 0, "last_frame": 5}
    assert operator.post(f"/episodes/{episode_id}/segments", json=body).status_code == 403
    assert supervisor.post(f"/episodes/{episode_id}/segments", json=body).status_code == 201


@pytest.mark.parametrize(
    ("body", "status", "needle"),
    [
        ({"kind": "recovery", "first_frame": 10, "last_frame": 5}, 422, "last_frame"),
        ({"kind": "recovery", "first_frame": 90, "last_frame": 100}, 422, "past the end"),
        ({"kind": "recovery", "first_frame": -1, "last_frame": 5}, 422, "body.first_frame"),
        ({"kind": "rescue", "first_frame": 0, "last_frame": 5}, 422, "body.kind"),
        ({"kind": "recovery", "first_frame": 0, "last_frame": 5, "score": "high"}, 422, "body.score"),
        ({"kind": "recovery", "first_frame": 0, "last_frame": 5, "labeled_by": "robot"}, 422, "body.labeled_by"),
        ({"kind": "correction", "first_frame": 15, "last_frame": 30}, 409, "overlap"),
    ],
)
def test_bad_segments_are_refused(operator, world, body, status, needle):
    episode_id = world.episode(length=100)
    world.segment(episode_id, first=10, last=20)
    r = operator.post(f"/episodes/{episode_id}/segments", json=body)
    assert r.status_code == status and needle in r.json()["message"]
    assert operator.get(f"/episodes/{episode_id}/segments").json()["total"] == 1


def test_operator_and_automatic_labels_coexist(operator, supervisor, world):
    episode_id = world.episode(length=100)
    world.segment(episode_id, first=10, last=20)
    auto = supervisor.post(
        f"/episodes/{episode_id}/segments",
        json={"kind": "recovery", "first_frame": 12, "last_frame": 25, "labeled_by": "auto", "score": 0.8},
    )
    assert auto.status_code == 201
    only_auto = operator.get(f"/episodes/{episode_id}/segments", params={"labeled_by": "auto"}).json()
    assert [s["id"] for s in only_auto["items"]] == [auto.json()["id"]]
    assert operator.get(f"/episodes/{episode_id}/segments").json()["total"] == 2


def test_segment_update_keeps_the_range_rules(operator, world):
    episode_id = world.episode(length=100)
    a = world.segment(episode_id, first=0, last=9)
    world.segment(episode_id, first=10, last=19)
    assert operator.patch(f"/segments/{a}", json={"last_frame": 12}).status_code == 409
    assert operator.patch(f"/segments/{a}", json={"first_frame": 50}).status_code == 422
    assert operator.get(f"/segments/{a}").json()["last_frame"] == 9
    assert operator.patch("/segments/9999", json={"kind": "demo"}).status_code == 404
    assert operator.post("/episodes/9999/segments", json={"kind": "demo", "first_frame": 0, "last_frame": 1}).status_code == 404
