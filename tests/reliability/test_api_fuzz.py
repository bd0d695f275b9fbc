"""The job API under bad input (issue 7 item 5): schemathesis against the service's own OpenAPI
schema, through HTTP, on a live uvicorn with a real Redis registry.

The API runs with the subprocess launcher and the training entry tests.reliability.fuzz_training
(returns at once), so a job the fuzz manages to create launches a real driver process that trains
nothing. Every operation of the schema gets a bounded number of generated requests (positive and
negative data, authenticated); a share of the path ids is replaced by ids of jobs that exist
(one succeeded, one failed), so cancel/resume/metrics see real records too, and for DELETE by ids
of two other finished jobs kept for it, which it removes. Checked per request:
- no 5xx (schemathesis `not_a_server_error`), documented status codes, responses conform to the
  schema and content type;
- a schema-invalid body gets a 4xx; a missing or malformed Authorization header (schemathesis's
  negative headers, sent as generated) gets 401;
- every 4xx is structured: JSON `{"detail": ...}` naming the problem, for a 422 a list of
  `{loc, msg, type}` errors;
- refused before any work starts: a POST /jobs answered other than 201 created no registry record.
Afterwards: every job the fuzz created had a driver launched (one driver log each, which stays
when a job is deleted) and ended `succeeded`, i.e. the config stored for it validated again in the
driver; DELETE removed both jobs kept for it; and explicit configs one step beyond each numeric
bound of the schema, bodies over the size limit, and hand-picked bodies that got a 500 before the
fixes (lone surrogates, NaN/Infinity, `~user` and over-long paths) are refused with a 4xx naming
the field, creating nothing.
"""
from __future__ import annotations

import itertools
import json
from collections import Counter

import pytest
import redis
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis import GenerationMode
from schemathesis.checks import (content_type_conformance, not_a_server_error, response_schema_conformance,
                                 status_code_conformance)

from qsgrpo.config import JobConfig

pytestmark = pytest.mark.timeout(300)
FUZZ_ENTRY = "tests.reliability.fuzz_training:run_training"
EXAMPLES = 15  # per operation and generation mode
# Not `negative_data_rejection`: it counts unknown query parameters (which FastAPI ignores) as data
# to reject; negative headers and bodies are checked by hand below.
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]
TALLY: Counter = Counter()
SEEDED: list[str] = []  # one succeeded job and one failed, for every operation on a job but DELETE
DOOMED: list[str] = []  # the same again, for DELETE (each of one attempt: none is resumed)


@pytest.fixture(scope="module")
def fuzz_api(api_factory):
    api = api_factory(training_entry=FUZZ_ENTRY, ray=False, QSGRPO_LAUNCHER="subprocess")
    with api.client() as client:
        for ids, names in ((SEEDED, ("seed-ok", "fail-seed")), (DOOMED, ("doom-ok", "fail-doom"))):
            ids += [client.post("/jobs", json={"name": name, "iterations": 1}).json()["id"] for name in names]
        for job_id in SEEDED + DOOMED:
            # exited too, so that a delete is not refused for a driver still exiting
            api.wait_exited(api.wait_for_state(client, job_id, {"succeeded", "failed"}, timeout_s=60)["driver_pid"])
    return api


@pytest.fixture(scope="module")
def api_schema(fuzz_api):
    return schemathesis.openapi.from_url(f"{fuzz_api.url}/openapi.json",
                                         headers={"Authorization": f"Bearer {fuzz_api.token}"})


@pytest.fixture(scope="module")
def registry_jobs(fuzz_api):
    client = redis.Redis.from_url(fuzz_api.env["QSGRPO_REDIS_URL"])
    key = f"{fuzz_api.env['QSGRPO_REDIS_PREFIX']}:jobs"
    yield lambda: client.zcard(key)
    client.close()


def schema_operations() -> list[tuple[str, str, bool]]:
    """(METHOD, path, takes input) of every operation of the app's schema (built offline: no I/O)."""
    from services.app import create_app

    return [(m.upper(), path, bool(op.get("parameters") or op.get("requestBody")))
            for path, ops in create_app().openapi()["paths"].items() for m, op in ops.items()]


def fuzz_cases() -> list:
    """Positive data for every operation, negative data where there is input to get wrong."""
    return [pytest.param(method, path, mode, id=f"{method} {path} {mode.value}")
            for method, path, takes_input in schema_operations()
            for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE)
            if takes_input or mode == GenerationMode.POSITIVE]


_ids = itertools.count()


def assert_structured_error(response) -> None:
    """A 4xx names its problem: JSON with `detail`; for 422 a list of {loc, msg, type}."""
    body = response.json()
    assert isinstance(body, dict) and body.get("detail"), response.text
    if response.status_code == 422:
        assert isinstance(body["detail"], list)
        for error in body["detail"]:
            assert isinstance(error["loc"], list) and error["loc"] and error["msg"] and error["type"], error
    else:
        assert isinstance(body["detail"], str), response.text


# schemathesis.pytest.from_fixture fails on pytest 9 (it reads `request.node._nodeid`), so each
# operation's strategy is driven by hypothesis directly; the checks are schemathesis's own.
@pytest.mark.parametrize("method, path, mode", fuzz_cases())
def test_no_request_gets_a_5xx_and_every_error_is_structured(method, path, mode, api_schema, fuzz_api, registry_jobs):
    operation = api_schema[path][method]

    @given(case=operation.as_strategy(generation_mode=mode))
    @settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    def one_request(case):
        n = next(_ids)
        if "job_id" in (case.path_parameters or {}) and n % 3 < 2:  # two in three: a job that exists
            case.path_parameters["job_id"] = (DOOMED if method == "DELETE" else SEEDED)[n % 3]
        negative = {loc.value for loc, info in case.meta.components.items() if info.mode == GenerationMode.NEGATIVE}
        jobs_before = registry_jobs()
        # A negative header is a missing or malformed Authorization: sent as generated, it must get 401.
        auth = {} if "header" in negative else {"headers": {"Authorization": f"Bearer {fuzz_api.token}"}}
        response = case.call(timeout=30, **auth)
        TALLY["requests"] += 1
        TALLY[f"status_{response.status_code}"] += 1
        TALLY["5xx"] += response.status_code >= 500
        TALLY["deleted"] += method == "DELETE" and response.status_code == 204
        case.validate_response(response, checks=CHECKS)
        if 400 <= response.status_code < 500:
            assert_structured_error(response)
        if "header" in negative:
            assert response.status_code == 401, response.text
        elif "body" in negative:
            assert 400 <= response.status_code < 500, response.text
        if method == "POST" and path == "/jobs":
            created = response.status_code == 201
            assert registry_jobs() - jobs_before == int(created), response.text
            TALLY["jobs_created"] += created

    one_request()


def beyond_bounds() -> list[tuple[tuple[str, ...], object]]:
    """(field location, value one step past its bound) for every bounded number of JobConfig."""
    schema_ = JobConfig.model_json_schema()
    out = []
    for section, prop in [(None, schema_)] + [(n, schema_["$defs"][d]) for n, d in _sections(schema_)]:
        for name, field in prop["properties"].items():
            loc = (name,) if section is None else (section, name)
            kinds = {field.get("type")} | {a.get("type") for a in field.get("anyOf", [])}
            bounds = field if "maximum" in field or "exclusiveMaximum" in field else next(
                (a for a in field.get("anyOf", []) if "maximum" in a or "exclusiveMaximum" in a), {})
            step = 1 if "integer" in kinds else 1e-6
            if "maximum" in bounds:
                out.append((loc, bounds["maximum"] + step))
            if "exclusiveMaximum" in bounds:
                out.append((loc, bounds["exclusiveMaximum"]))
    return out


def _sections(schema_: dict) -> list[tuple[str, str]]:
    return [(name, field["$ref"].rsplit("/", 1)[-1])
            for name, field in schema_["properties"].items() if "$ref" in field]


def test_every_integer_field_is_bounded():
    """A work size without an upper bound would let one body ask for unbounded work."""
    schema_ = JobConfig.model_json_schema()
    unbounded = []
    for section, prop in [(None, schema_)] + [(n, schema_["$defs"][d]) for n, d in _sections(schema_)]:
        for name, field in prop["properties"].items():
            variants = [field] + field.get("anyOf", [])
            if any(v.get("type") == "integer" and "maximum" not in v for v in variants):
                unbounded.append(name if section is None else f"{section}.{name}")
    assert unbounded == []


def test_configs_beyond_each_limit_are_refused_before_any_work(fuzz_api, registry_jobs):
    cases = beyond_bounds()
    names = {".".join(loc) for loc, _ in cases}
    assert {"iterations", "group.g", "search.k", "search.b", "search.d", "search.max_tokens",
            "engine.max_model_len", "data.samples_per_iteration", "ray.rollout_actors"} <= names
    before = registry_jobs()
    with fuzz_api.client() as client:
        for loc, value in cases:
            body = {loc[0]: value} if len(loc) == 1 else {loc[0]: {loc[1]: value}}
            reply = client.post("/jobs", json=body)
            assert reply.status_code == 422, (loc, reply.text)
            assert [tuple(e["loc"]) for e in reply.json()["detail"]] == [("body", *loc)], reply.text
        limit = int(fuzz_api.env["QSGRPO_MAX_BODY_BYTES"])
        huge = json.dumps({"name": "x" * (limit + 1)}).encode()
        oversized = client.post("/jobs", content=huge, headers={"Content-Type": "application/json"})
        assert oversized.status_code == 413 and str(limit) in oversized.json()["detail"]
    assert registry_jobs() == before
    TALLY["beyond_limit_refused"] += len(cases) + 1


# Bodies that got a 500 before the fixes in services/app.py and services/paths.py (raw JSON text:
# Python's json accepts NaN/Infinity and lone-surrogate escapes, so FastAPI does too).
ADVERSARIAL = [
    (b'{"name": "\\ud800"}', ("body", "name")),
    (b'{"out_dir": "jobs/\\udc80"}', ("body", "out_dir")),
    (b'{"\\ud800": 1}', ("body",)),
    (b'{"iterations": 1e400}', ("body", "iterations")),
    (b'{"iterations": NaN}', ("body", "iterations")),
    (b'{"optim": {"max_grad_norm": Infinity}}', ("body", "optim", "max_grad_norm")),
    (b'{"data": {"l2_threshold": Infinity}}', ("body", "data", "l2_threshold")),
    (b'{"optim": {"lr": NaN}}', ("body", "optim", "lr")),
    (b'{"policy": {"model_path": "~no-such-user-q/x"}, "data": {"hard_split": "h.jsonl"}}',
     ("body", "policy", "model_path")),
    (b'{"policy": {"cache_dir": "' + b"c" * 300 + b'"}}', ("body", "policy", "cache_dir")),
    (b'{"out_dir": "' + b"a/" * 600 + b'"}', ("body", "out_dir")),
]


@pytest.mark.parametrize("body, loc", ADVERSARIAL, ids=[str(i) for i in range(len(ADVERSARIAL))])
def test_adversarial_bodies_get_a_422_naming_the_field(fuzz_api, registry_jobs, body, loc):
    before = registry_jobs()
    with fuzz_api.client() as client:
        reply = client.post("/jobs", content=body, headers={"Content-Type": "application/json"})
    assert reply.status_code == 422, reply.text
    assert [tuple(e["loc"]) for e in reply.json()["detail"]] == [loc]
    assert registry_jobs() == before
    TALLY["adversarial_refused"] += 1


def test_fuzzed_jobs_launched_drivers_that_trained_nothing_and_totals(fuzz_api, figures):
    assert TALLY["requests"] >= len(schema_operations()) * EXAMPLES, TALLY  # the fuzz ran
    with fuzz_api.client() as client:
        jobs = client.get("/jobs", params={"limit": 1000}).json()["jobs"]
        mine = [j for j in jobs if j["id"] not in SEEDED + DOOMED]
        for job in mine:
            final = fuzz_api.wait_for_state(client, job["id"], {"succeeded", "failed", "cancelled"}, timeout_s=120)
            assert final["state"] == ("failed" if job["name"].startswith("fail") else "succeeded"), final
    logs = list((fuzz_api.data_root / "logs").glob("*.log"))
    assert TALLY["deleted"] == len(DOOMED) and not set(DOOMED) & {j["id"] for j in jobs}
    # one driver per submission, none for a refused body; a deleted job's log stays
    assert len(logs) == sum(_attempts(fuzz_api)) + len(DOOMED)
    assert TALLY["5xx"] == 0
    figures.update(requests=TALLY["requests"], five_xx=TALLY["5xx"], jobs_created=TALLY["jobs_created"],
                   beyond_limit_refused=TALLY["beyond_limit_refused"], adversarial_refused=TALLY["adversarial_refused"],
                   drivers_launched=len(logs), jobs_deleted=TALLY["deleted"],
                   statuses={k[7:]: v for k, v in sorted(TALLY.items()) if k.startswith("status_")},
                   schemathesis=schemathesis.SCHEMATHESIS_VERSION, examples_per_operation=EXAMPLES)


def _attempts(api) -> list[int]:
    with api.client() as client:
        return [client.get(f"/jobs/{j['id']}").json()["attempts"]
                for j in client.get("/jobs", params={"limit": 1000}).json()["jobs"]]
