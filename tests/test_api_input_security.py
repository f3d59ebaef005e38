"""Bad input and security of the REST API: expected status and a message naming the field;
tokens on every write endpoint and on /policy; the import-path objective allowlist; body limit."""

from __future__ import annotations

import copy
import ipaddress
import json
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from service_fixtures import TINY_SPEC, start_serve, wait_status

from bench.common import stop
from ctxcore.spec import MAX_INNER_ITERATIONS, MAX_OUTER_ITERATIONS
from services.api.main import create_app
from services.api.settings import Settings


@pytest.fixture(scope="module")
def app_client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[TestClient, str]]:
    """A server with one completed study (so /policy answers) and a small body limit."""
    db = tmp_path_factory.mktemp("input") / "ctx.db"
    settings = Settings(database_url=f"sqlite:///{db}", workers=0, max_body_bytes=64 * 1024,
                        objective_modules="tests.reliability_objectives")
    with TestClient(create_app(settings)) as c:
        sid = c.post("/studies", json=TINY_SPEC).json()["id"]
        assert wait_status(c, sid, timeout=120)["status"] == "completed"
        yield c, sid


def _spec(**changes: object) -> dict:
    spec = copy.deepcopy(TINY_SPEC)
    for path, value in changes.items():
        node = spec
        keys = path.split("__")
        for k in keys[:-1]:
            node = node[int(k)] if isinstance(node, list) else node[k]
        last = keys[-1]
        if isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value
    return spec


def _dims(n: int, prefix: str) -> list[dict]:
    return [{"name": f"{prefix}{i}", "low": 0.0, "high": 1.0} for i in range(n)]


BAD_SPECS = [
    ("inverted bounds", _spec(variables__0={"name": "z", "low": 2.0, "high": 1.0}),
     "variables.0", "must be < high"),
    ("equal bounds", _spec(contexts__0={"name": "t", "low": 1.0, "high": 1.0}),
     "contexts.0", "must be < high"),
    ("infinite bound", _spec(variables__0={"name": "z", "low": "-Infinity", "high": 1.0}),
     "variables.0.low", "finite"),
    ("NaN bound", _spec(contexts__0={"name": "t", "low": 0.0, "high": "NaN"}),
     "contexts.0.high", "finite"),
    ("0 dimensions", _spec(variables=[]), "variables", "at least 1"),
    ("9 dimensions", _spec(contexts=_dims(9, "c")), "contexts", "at most 8"),
    ("duplicate names", _spec(variables=[{"name": "t", "low": 0, "high": 1}]), "spec",
     "duplicate"),
    ("unknown objective", _spec(objective={"name": "no.such.objective"}), "objective",
     "unknown objective"),
    ("params of the wrong type",
     _spec(objective={"name": "synthetic.quadratic1d", "params": {"noise_sd": "loud"}}),
     "objective", "objective.params.noise_sd"),
    ("outer iterations over the limit",
     _spec(outer={"iterations": MAX_OUTER_ITERATIONS + 1, "initial": 1}), "outer.iterations",
     f"less than or equal to {MAX_OUTER_ITERATIONS}"),
    ("inner iterations over the limit",
     _spec(inner={"iterations": MAX_INNER_ITERATIONS + 1, "initial": 1}), "inner.iterations",
     f"less than or equal to {MAX_INNER_ITERATIONS}"),
    ("simulations of the wrong type", _spec(objective={"name": "synthetic.quadratic1d",
                                                       "simulations": "many"}),
     "objective.simulations", "integer"),
    ("ipv with the ICM model", _spec(variables=_dims(2, "v"),
                                     outer={"iterations": 3, "initial": 1, "sampling": "ipv"}),
     "spec", "outer.sampling 'ipv' with several variables needs solution_model.outputs"),
    ("known noise from one run", _spec(surrogate={"noise": "known"},
                                       objective={"name": "synthetic.quadratic1d",
                                                  "simulations": 1}),
     "spec", "objective.simulations >= 2"),
    ("CGP-UCB delta outside (0, 1)", _spec(inner={"iterations": 2, "beta_delta": 1.5}),
     "inner.beta_delta", "less than 1"),
]


@pytest.mark.parametrize(("case", "body", "field", "text"), BAD_SPECS,
                         ids=[c[0] for c in BAD_SPECS])
def test_bad_spec_is_422_naming_the_field(app_client, case: str, body: dict, field: str,
                                          text: str) -> None:
    client, _ = app_client
    before = client.get("/studies").json()["count"]
    # NaN/Infinity are not JSON: send them the way a lenient client would
    r = client.post("/studies", content=json.dumps(body), headers={"content-type":
                                                                    "application/json"})
    assert r.status_code == 422, (case, r.text)
    out = r.json()
    fields = [e["field"] for e in out["errors"]]
    assert field in fields, (case, out)
    assert text in out["detail"], (case, out)
    assert client.get("/studies").json()["count"] == before  # nothing stored


def test_policy_bad_contexts(app_client) -> None:
    client, sid = app_client
    r = client.get(f"/policy/{sid}", params={"context": "1,2"})
    assert r.status_code == 422 and r.json()["errors"][0]["field"].startswith("context")
    assert "expected 1 values" in r.json()["detail"]
    for bad in ("abc", "1;2", "", "nan", "inf"):
        r = client.get(f"/policy/{sid}", params={"context": bad})
        assert r.status_code == 422, (bad, r.text)
        assert r.json()["errors"][0]["field"].startswith("context"), (bad, r.json())
    r = client.post(f"/policy/{sid}", json={"contexts": [["x"]]})
    assert r.status_code == 422 and r.json()["errors"][0]["field"].startswith("contexts.0.0")
    r = client.post(f"/policy/{sid}", json={"contexts": [[1.0, 2.0]]})
    assert r.status_code == 422 and "contexts.0" in r.json()["detail"]
    r = client.post(f"/policy/{sid}", json={"contexts": []})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "contexts"
    # out of the box: an answer, flagged
    r = client.get(f"/policy/{sid}", params={"context": "7.5"})
    assert r.status_code == 200 and r.json()["in_domain"] is False
    r = client.post(f"/policy/{sid}", json={"contexts": [[-3.0], [1.0]]})
    assert [a["in_domain"] for a in r.json()["results"]] == [False, True]


def test_unknown_study_and_no_policy_yet(app_client, tmp_path: Path,
                                        monkeypatch: pytest.MonkeyPatch) -> None:
    client, _ = app_client
    for path in ("/studies/nope", "/studies/nope/evaluations", "/studies/nope/policy"):
        r = client.get(path)
        assert r.status_code == 404 and "nope" in r.json()["detail"], path
    assert client.get("/policy/nope", params={"context": "1"}).status_code == 404
    spec = {**TINY_SPEC, "outer": {"iterations": 3, "initial": 1}, "name": "nopolicy"}
    # the gated objective holds the study's very first run: it cannot have a policy
    gate = tmp_path / "gate"
    gate.mkdir()
    monkeypatch.setenv("CTX_TEST_GATE", str(gate))
    monkeypatch.setenv("CTX_TEST_GATE_FREE", "0")
    spec["objective"] = {**spec["objective"], "name": "tests.reliability_objectives:gated"}
    sid = client.post("/studies", json=spec).json()["id"]
    try:
        deadline = time.monotonic() + 30
        while not (gate / "blocked").exists():
            assert time.monotonic() < deadline, "the first run never started"
            time.sleep(0.02)
        assert client.get(f"/studies/{sid}").json()["policy_version"] == 0
        r = client.get(f"/policy/{sid}", params={"context": "1"})
        assert r.status_code == 409 and "no policy yet" in r.json()["detail"]
        r = client.post(f"/policy/{sid}", json={"contexts": [[1.0]]})
        assert r.status_code == 409 and "no policy yet" in r.json()["detail"]
    finally:
        client.post(f"/studies/{sid}/cancel")
        (gate / "open").touch()
        assert client.get(f"/studies/{sid}/policy").status_code == 409
    client.post(f"/studies/{sid}/cancel")


def test_body_over_the_limit_is_413(app_client) -> None:
    client, sid = app_client
    big = {**TINY_SPEC, "name": "x" * 100, "pad": "y" * (70 * 1024)}
    r = client.post("/studies", json=big)
    assert r.status_code == 413 and "65536 bytes" in r.json()["detail"]
    r = client.post(f"/policy/{sid}", json={"contexts": [[1.0]] * 20_000})
    assert r.status_code == 413

    def chunks() -> Iterator[bytes]:  # no Content-Length: counted as it streams
        yield b'{"contexts": ['
        for _ in range(20_000):
            yield b"[1.0],"
        yield b"[1.0]]}"

    r = client.post(f"/policy/{sid}", content=chunks(),
                    headers={"content-type": "application/json"})
    assert r.status_code == 413
    # just under the limit is fine
    assert client.post(f"/policy/{sid}", json={"contexts": [[1.0]] * 1000}).status_code == 200


# -- security ----------------------------------------------------------------------------------
WRITES = [("post", "/studies"), ("post", "/studies/{sid}/pause"),
          ("post", "/studies/{sid}/resume"), ("post", "/studies/{sid}/cancel")]
POLICY = [("get", "/policy/{sid}?context=1"), ("post", "/policy/{sid}")]


def _call(c: TestClient, method: str, path: str, sid: str, token: str | None):
    headers = {} if token is None else {"Authorization": token}
    body = TINY_SPEC if path == "/studies" else {"contexts": [[1.0]]}
    return c.request(method.upper(), path.format(sid=sid), headers=headers,
                     json=body if method == "post" else None)


@pytest.mark.timeout(120)
def test_tokens_on_every_write_endpoint_and_policy(tmp_path: Path) -> None:
    settings = Settings(database_url=f"sqlite:///{tmp_path / 't.db'}", workers=0,
                        api_token="w-secret", policy_token="p-secret")
    with TestClient(create_app(settings)) as c:
        sid = c.post("/studies", json=TINY_SPEC,
                     headers={"Authorization": "Bearer w-secret"}).json()["id"]
        wrong = ["Bearer nope", "Bearer w-secre", "Bearer w-secret2", "Basic w-secret",
                 "w-secret", "Bearer ", "Bearer p-secret"]
        for method, path in WRITES:
            for token in [None, *wrong]:
                r = _call(c, method, path, sid, token)
                assert r.status_code == 401, (path, token, r.text)
                assert r.json() == {"detail": "unauthorized"}
                assert r.headers["www-authenticate"] == "Bearer"
        for method, path in POLICY:
            for token in [None, *[w.replace("p-secret", "w-secret") for w in wrong]]:
                r = _call(c, method, path, sid, token)
                assert r.status_code == 401, (path, token, r.text)
                assert r.json() == {"detail": "unauthorized"}
        # the right tokens
        for method, path in POLICY:
            r = _call(c, method, path, sid, "Bearer p-secret")
            assert r.status_code in (200, 409), r.text  # 409 until the first policy
        ok = {"/studies": 201, "/studies/{sid}/pause": 200, "/studies/{sid}/resume": 200,
              "/studies/{sid}/cancel": 200}
        for method, path in WRITES:
            r = _call(c, method, path, sid, "Bearer w-secret")
            assert r.status_code == ok[path], (path, r.text)
        # reads stay open
        assert c.get(f"/studies/{sid}").status_code == 200
        assert c.get("/healthz").status_code == 200


def test_import_path_objectives_need_the_allowlist(tmp_path: Path) -> None:
    spec = {**TINY_SPEC, "objective": {"name": "tests.reliability_objectives:slow",
                                       "simulations": 1}}
    cases = [("", 422), ("tests.other", 422), ("tests.reliability_objectivesX", 422),
             ("tests", 201), ("tests.reliability_objectives", 201)]
    for i, (allowed, status) in enumerate(cases):
        settings = Settings(database_url=f"sqlite:///{tmp_path / f'a{i}.db'}", workers=0,
                            objective_modules=allowed)
        with TestClient(create_app(settings)) as c:
            r = c.post("/studies", json=spec)
            assert r.status_code == status, (allowed, r.text)
            if status == 422:
                body = r.json()
                assert body["errors"][0]["field"] == "objective.name"
                assert body["detail"].startswith("objective.name: ")
                assert "not allowed" in body["detail"]
                assert c.get("/studies").json()["count"] == 0
            else:
                c.post(f"/studies/{r.json()['id']}/cancel")
    # os.system & co. are refused without importing anything
    settings = Settings(database_url=f"sqlite:///{tmp_path / 'b.db'}", workers=0,
                        objective_modules="tests")
    with TestClient(create_app(settings)) as c:
        r = c.post("/studies", json={**spec, "objective": {"name": "os:system"}})
        assert r.status_code == 422 and r.json()["errors"][0]["field"] == "objective.name"


def _listening(port: int) -> list[str]:
    """The local addresses of the TCP sockets listening on ``port`` (from /proc/net/tcp*)."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            addr, _, hexport = local.partition(":")
            if state == "0A" and int(hexport, 16) == port:  # 0A: LISTEN
                raw = bytes.fromhex(addr)
                # the kernel prints each 32-bit word in host (little-endian) order
                words = [raw[i:i + 4][::-1] for i in range(0, len(raw), 4)]
                found.append(str(ipaddress.ip_address(b"".join(words))))
    return found


def test_server_binds_loopback_by_default(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                          ) -> None:
    """What a real ``ctx serve`` without ``CTX_HOST`` / ``--host`` listens on: 127.0.0.1."""
    monkeypatch.delenv("CTX_HOST", raising=False)
    proc, base = start_serve({"CTX_DATABASE_URL": f"sqlite:///{tmp_path / 'b.db'}",
                              "CTX_WORKERS": "0"}, tmp_path / "serve.log")
    try:
        port = int(base.rsplit(":", 1)[1])
        assert _listening(port) == ["127.0.0.1"]
    finally:
        stop(proc)
    assert _listening(port) == []


def test_sql_is_parameterized() -> None:
    # no SQL built from strings in the service: every query goes through SQLAlchemy
    # constructs with bound parameters
    import re

    root = Path(__file__).resolve().parent.parent
    pattern = re.compile(r"((?<![\w.])text\(|exec_driver_sql|\.execute\(\s*f[\"']|"
                         r"\b(SELECT|INSERT|UPDATE|DELETE) .*(%s|\{|\+|\.format))")
    files = [*(root / "services").rglob("*.py"), *(root / "migrations").rglob("*.py")]
    offenders = [f"{p}:{i}" for p in files
                 for i, line in enumerate(p.read_text().splitlines(), 1)
                 if pattern.search(line) and not line.lstrip().startswith("#")]
    assert offenders == []
