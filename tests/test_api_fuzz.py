"""Schemathesis against a live `ida-study serve`: every operation of its OpenAPI spec, valid
(positive) and invalid (negative) requests generated from the spec, with the admin's credentials.
No answer may be a 5xx, and the server's log may show no traceback."""

from __future__ import annotations

import os
import time

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from live_support import AUTH, ServeProcess, pilot_protocol

pytestmark = pytest.mark.slow
# Examples per operation and generation mode; 2 x ~12 operations x this, bounded so the run stays
# under a minute here. IDA_STUDY_FUZZ_EXAMPLES=200 for a longer campaign (docs/reliability.md).
EXAMPLES = int(os.environ.get("IDA_STUDY_FUZZ_EXAMPLES", "20"))


def test_generated_requests_from_the_openapi_spec_get_no_5xx(tmp_path):
    server = ServeProcess(tmp_path, pilot_protocol(tmp_path)).start()
    cases: dict[str, int] = {}
    server_errors: list[str] = []
    try:
        with httpx.Client(timeout=30) as http:
            for pid in ("F1", "F2"):  # rows for the ids and tokens to land on, now and then
                server.enrol_to_practice(http, pid)
        schema = schemathesis.openapi.from_url(server.url + "/openapi.json")
        t0 = time.monotonic()
        operations = [result.ok() for result in schema.get_all_operations()]
        assert len(operations) >= 10  # the admin, game and participant API
        for op in operations:
            for mode in schemathesis.GenerationMode:
                _fuzz(op, mode, cases, server_errors)
        seconds = time.monotonic() - t0
    finally:
        server.stop()
    total = sum(cases.values())
    print(f"schemathesis: {total} requests over {len(cases)} operations in {seconds:.0f} s, "
          f"{len(server_errors)} 5xx")
    assert not server_errors, "\n".join(server_errors[:20])
    assert len(cases) == len(operations) and total >= 5 * len(operations)
    assert "Traceback" not in server.output(), server.output()[-5000:]


def _fuzz(op, mode, cases: dict[str, int], server_errors: list[str]) -> None:
    @settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True,
              phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
    @given(case=op.as_strategy(generation_mode=mode))
    def check(case):
        response = case.call(headers={**(case.headers or {}), **AUTH}, timeout=30)
        cases[op.label] = cases.get(op.label, 0) + 1
        if response.status_code >= 500:
            server_errors.append(f"{mode.value} {op.label}: {response.status_code} {case.path_parameters} "
                                 f"{case.query} {str(case.body)[:200]} -> {response.text[:300]}")

    try:
        check()
    except Unsatisfiable:  # nothing to make invalid (an operation without parameters or body)
        assert mode is schemathesis.GenerationMode.NEGATIVE, op.label
