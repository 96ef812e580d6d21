"""Schemathesis fuzzes every operation of the OpenAPI schema (valid and invalid inputs): no 5xx.

The app runs on a migrated SQLite database seeded with a few of every resource, so generated
ids sometimes hit real rows; requests carry the bootstrap admin token so every route's body
runs, not only the auth guard. Hypothesis is derandomized so a failure reproduces.
"""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode

from tests.server.conftest import ADMIN_TOKEN

EXAMPLES_PER_OPERATION = 10  # hypothesis examples per operation and mode; keeps the file well under 90 s
AUTH = {"Authorization": f"Bearer {ADMIN_TOKEN}"}


@pytest.fixture
def seeded_app(app, world):
    """The app over a database holding a few of every resource (with frames on disk)."""
    for _ in range(2):
        episode_id = world.episode()
        world.segment(episode_id)
        world.frames(app.state.frames, episode_id, n=3)
        world.job()
        world.evaluation(trials=2)
    return app


@pytest.mark.slow
@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE], ids=lambda m: m.value)
def test_no_operation_returns_a_server_error(seeded_app, mode):
    schema = schemathesis.openapi.from_asgi("/openapi.json", seeded_app)
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 40  # every route of the API is in the schema
    failures: list[str] = []
    unsatisfiable: list[str] = []
    statuses: dict[int, int] = {}
    calls = 0

    for operation in operations:

        @settings(
            max_examples=EXAMPLES_PER_OPERATION,
            deadline=None,
            derandomize=True,
            database=None,
            suppress_health_check=list(HealthCheck),
        )
        @given(case=operation.as_strategy(generation_mode=mode))
        def fuzz(case) -> None:
            nonlocal calls
            calls += 1
            response = case.call(headers=AUTH)
            statuses[response.status_code] = statuses.get(response.status_code, 0) + 1
            assert response.status_code < 500, (
                f"{case.method} {case.formatted_path} -> {response.status_code}: "
                f"query={case.query} body={case.body!r}\n{response.text[:1000]}"
            )

        try:
            fuzz()
        except AssertionError as exc:
            failures.append(str(exc))
        except Unsatisfiable:
            # Negative mode has nothing to break in an operation without parameters or body.
            assert mode == GenerationMode.NEGATIVE, operation.label
            unsatisfiable.append(operation.label)
    assert not failures, "\n\n".join(failures)
    assert calls >= len(operations) - len(unsatisfiable)
    assert len(unsatisfiable) < len(operations) // 4, unsatisfiable
    # The fuzzing reached the routes' code: valid inputs succeed somewhere, invalid ones are refused.
    if mode == GenerationMode.POSITIVE:
        assert sum(n for code, n in statuses.items() if 200 <= code < 300) > len(operations), statuses
    else:
        assert statuses.get(422, 0) > len(operations), statuses
