"""The API fuzzed from its own OpenAPI schema (schemathesis, in-process ASGI transport) against SQLite and, when
PostgreSQL is installed, a throw-away PostgreSQL cluster: no 5xx, and every error a 4xx JSON body
``{"error": ..., "status": ...}``.

Cases come in both of schemathesis' modes (valid by the schema, and deliberately invalid); half of them are
aimed at a real session: its id in the path and its token (or the admin's) in ``Authorization``, so the
generated bodies reach the validation code instead of stopping at a 401/404. ``LIDARSLAM_API_EXAMPLES`` sets
the examples per operation and mode (default 6); ``LIDARSLAM_API_STATS`` names a JSON file for the counts.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reliability_helpers import ADMIN, pg_cluster
from schemathesis import GenerationMode

from lidarslam.service.app import create_app
from lidarslam.service.settings import Limits, Settings

EXAMPLES = int(os.environ.get("LIDARSLAM_API_EXAMPLES", "6"))
STATS: dict[str, dict[str, int]] = {}
LIMITS = Limits(request_rate_per_s=1e6, request_burst=10**6, upload_rate_per_s=1e6, upload_burst=10**6)


def _operation_labels() -> list[str]:
    with tempfile.TemporaryDirectory() as tmp:
        app = create_app(Settings(db_url=f"sqlite:///{tmp}/schema.db", admin_token=ADMIN))
        schema = schemathesis.openapi.from_asgi("/openapi.json", app)
        # Invalid cases need something to make invalid: a body or query parameters (ids are free strings).
        labels = [
            (op.label, bool(len(op.query) or len(op.body))) for op in (r.ok() for r in schema.get_all_operations())
        ]
        app.state.db.dispose()
    return labels


LABELS = _operation_labels()
CASES = [pytest.param(label, GenerationMode.POSITIVE, id=f"{label} valid") for label, _ in LABELS] + [
    pytest.param(label, GenerationMode.NEGATIVE, id=f"{label} invalid") for label, negatable in LABELS if negatable
]


@pytest.fixture(scope="module")
def postgres() -> Iterator[Any]:
    with pg_cluster() as cluster:
        yield cluster


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def api(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path_factory.mktemp('api') / 'fuzz.db'}"
    else:
        cluster = request.getfixturevalue("postgres")
        if cluster is None:
            pytest.skip("PostgreSQL is not installed (initdb/pg_ctl not found)")
        url = cluster.fresh_database("schemathesis")
    app = create_app(Settings(db_url=url, admin_token=ADMIN, limits=LIMITS))
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    yield request.param, app, {r.ok().label: r.ok() for r in schema.get_all_operations()}
    app.state.db.dispose()


@pytest.fixture(scope="module", autouse=True)
def _write_stats() -> Iterator[None]:
    yield
    out = os.environ.get("LIDARSLAM_API_STATS")
    if out:
        Path(out).write_text(json.dumps(STATS, indent=1, sort_keys=True))


def _new_session(app: Any, kind: str) -> tuple[str, str]:
    from lidarslam.service import store

    params: dict[str, Any] = (
        {"angles": np.linspace(-1.5, 1.5, 50).tolist(), "range_min": 0.1, "range_max": 20.0}
        if kind == "lidar2d"
        else {"width": 8, "height": 6, "intrinsics": {"fx": 5.0, "fy": 5.0, "cx": 4.0, "cy": 3.0}}
    )
    return store.create_session(app.state.db, kind, params, "fuzz", max_sessions=10**6, token_ttl_s=None)


def _header(res: Any, name: str) -> str:
    value = res.headers.get(name) or res.headers.get(name.title()) or ""
    return value[0] if isinstance(value, list) else str(value)


def check_response(res: Any, label: str) -> None:
    assert res.status_code < 500, f"{label}: {res.status_code} {res.text[:300]}"
    if res.status_code >= 400:
        ctype = _header(res, "content-type")
        assert ctype.startswith("application/json"), f"{label}: {res.status_code} error with content-type {ctype!r}"
        body = json.loads(res.text)
        assert isinstance(body, dict) and body.get("status") == res.status_code, f"{label}: {body}"
        assert isinstance(body.get("error"), str) and body["error"], f"{label}: {body}"
        if res.status_code == 503:
            assert _header(res, "retry-after"), f"{label}: 503 without Retry-After"


@pytest.mark.parametrize(("label", "mode"), CASES)
def test_api_never_5xx_and_errors_are_json(api: Any, label: str, mode: GenerationMode) -> None:
    db_name, app, operations = api
    operation = operations[label]

    has_inputs = bool(len(operation.query) or len(operation.body))

    @settings(
        max_examples=EXAMPLES if has_inputs else max(2, EXAMPLES // 2),
        deadline=None,
        database=None,
        derandomize=EXAMPLES <= 20,
        suppress_health_check=list(HealthCheck),
    )
    @given(case=operation.as_strategy(mode), aim=st.sampled_from(["random", "own", "admin", "foreign"]),
           kind=st.sampled_from(["lidar2d", "depth"]))  # fmt: skip
    def run(case: Any, aim: str, kind: str) -> None:
        if aim != "random" and "sid" in (case.path_parameters or {}):
            sid, token = _new_session(app, kind)
            _other, foreign = _new_session(app, kind)
            case.path_parameters["sid"] = sid
            case.headers = {**(case.headers or {}), "Authorization": "Bearer " + {"own": token, "admin": ADMIN,
                                                                                  "foreign": foreign}[aim]}  # fmt: skip
        elif aim == "admin":
            case.headers = {**(case.headers or {}), "Authorization": f"Bearer {ADMIN}"}
        if label.endswith("/events"):  # a bounded stream: the in-process transport never disconnects
            case.query = {**(case.query or {}), "max_s": 0.05}
        key = f"{db_name} {label}"
        row = STATS.setdefault(key, {"tried": 0, "clean": 0})
        row["tried"] += 1
        res = case.call()
        check_response(res, f"{key} [{aim}]")
        row["clean"] += 1

    run()
