"""``StudyClient`` and the remote ``ctx`` commands against a real ``ctx serve`` process, on SQLite
and on PostgreSQL (a fresh database per module run), compared with direct requests to the same
server; and YAML bodies of ``POST /studies`` (the same 422 field errors as JSON)."""

from __future__ import annotations

import contextlib
import json
import os
import pty
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import httpx
import pytest
import yaml
from service_fixtures import (  # noqa: F401
    CTX,
    ROOT,
    TINY_SPEC,
    db_url,
    default_sigint,
    free_port,
    pg_url,
    scratch_pg_database,
    start_serve,
    stop,
)

from ctxcore import client as cc
from ctxcore.client import StudyClient
from ctxcore.policy import Policy
from ctxcore.spec import StudySpec

TOKEN = "remote-secret"
MAX_BODY = 65536
SLOW = "tests.reliability_objectives:slow"  # quadratic1d after CTX_TEST_SLEEP s per run
SERVER_ENV = {"CTX_WORKERS": "0", "CTX_API_TOKEN": TOKEN, "CTX_MAX_BODY_BYTES": str(MAX_BODY),
              "CTX_OBJECTIVE_MODULES": "tests.reliability_objectives", "CTX_BATCH_ATTEMPTS": "1",
              "CTX_TEST_SLEEP": "0.2", "CTX_LEASE_TTL": "5", "CTX_TORCH_THREADS": "1",
              "CTX_RESUME_ON_START": "false", "PYTHONPATH": str(ROOT)}
#: A study that runs ≥ 0.6 s per evaluation (3 runs of 0.2 s) for ≥ 60 evaluations.
LONG_SPEC = {**TINY_SPEC, "name": "long",
             "objective": {"name": SLOW, "simulations": 3, "batch_size": 3},
             "outer": {"iterations": 30, "initial": 1}, "inner": {"iterations": 2, "initial": 2}}
#: Every evaluation fails (``raises`` refuses z > 1): the first context has no data, the study
#: fails.
FAILING_SPEC = {**TINY_SPEC, "name": "failing",
                "objective": {"name": "tests.reliability_objectives:raises", "simulations": 2},
                "variables": [{"name": "z", "low": 1.5, "high": 2.0}]}
BAD_SPEC = {**TINY_SPEC, "objective": {"name": "synthetic.quadratic1d", "simulations": 0},
            "variables": [{"name": "z", "low": 2.0, "high": 1.0}],
            "outer": {"iterations": 1, "initial": 3}}
YAML_TYPES = ("application/yaml", "application/x-yaml", "text/yaml")


@dataclass
class Server:
    base: str
    proc: subprocess.Popen[bytes]
    log: Path
    raw: httpx.Client  # direct requests: the reference every answer is compared with

    def cli(self, *args: str, token: str | None = TOKEN, timeout: float = 120,
            **env: str) -> subprocess.CompletedProcess[str]:
        """Run ``ctx ARGS`` against this server (``CTX_URL``, ``CTX_API_TOKEN``)."""
        full = {**os.environ, "CTX_URL": self.base, **env}
        full.pop("CTX_API_TOKEN", None)
        if token is not None:
            full["CTX_API_TOKEN"] = token
        out = subprocess.run([CTX, *args], cwd=ROOT, env=full, capture_output=True, text=True,
                             timeout=timeout)
        assert "Traceback" not in out.stderr + out.stdout, out.stderr
        return out


@contextlib.contextmanager
def _server(db: str, log: Path) -> Iterator[Server]:
    proc, base = start_serve({**SERVER_ENV, "CTX_DATABASE_URL": db}, log)
    raw = httpx.Client(base_url=base, timeout=30,
                       headers={"Authorization": f"Bearer {TOKEN}"})
    try:
        yield Server(base, proc, log, raw)
    finally:
        raw.close()
        stop(proc)  # (its log holds the failing study's traceback: the orchestrator logs it)


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def server(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
           ) -> Iterator[Server]:
    """One ``ctx serve`` per backend for the module (fresh SQLite file / PostgreSQL database)."""
    tmp = tmp_path_factory.mktemp(f"remote-{request.param}")
    with contextlib.ExitStack() as stack:
        db = (f"sqlite:///{tmp / 'ctx.db'}" if request.param == "sqlite"
              else stack.enter_context(scratch_pg_database()))
        yield stack.enter_context(_server(db, tmp / "serve.log"))


@pytest.fixture(scope="module")
def spec_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("specs") / "tiny.yaml"
    path.write_text(yaml.safe_dump(TINY_SPEC, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def done(server: Server, spec_file: Path) -> str:
    """A completed tiny study, submitted as a YAML file by the client."""
    with StudyClient(server.base, token=TOKEN) as c:
        study = c.submit(spec_file)
        assert c.wait(study.id, progress=False, timeout=120).status == "completed"
    return study.id


def _write(tmp: Path, name: str, spec: dict) -> Path:
    path = tmp / name
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


def _all_evaluations(server: Server, sid: str) -> list[dict]:
    body = server.raw.get(f"/studies/{sid}/evaluations", params={"limit": 1000}).json()
    assert body["count"] == len(body["data"])
    return body["data"]


# -- StudyClient -----------------------------------------------------------------------------
@pytest.mark.timeout(180)
def test_client_reads_match_the_endpoints(server: Server, done: str) -> None:
    c = StudyClient(server.base)  # reads need no token
    st = c.get(done)
    raw = server.raw.get(f"/studies/{done}").json()
    assert st.model_dump(mode="json") == cc.Study.model_validate(raw).model_dump(mode="json")
    assert st.status == raw["status"] == "completed" and st.name == "tiny"
    assert st.progress.evaluations == StudySpec.model_validate(TINY_SPEC).total_evaluations

    listed = c.list()
    raw_list = server.raw.get("/studies", params={"limit": 1000}).json()
    assert [s.id for s in listed] == [s["id"] for s in raw_list["data"]]
    assert done in [s.id for s in listed]

    # every page: pages of 2 over 6 evaluations equal one page of 1000
    raw_evs = _all_evaluations(server, done)
    assert len(raw_evs) == st.progress.evaluations
    c.PAGE = 2
    assert [e.model_dump(mode="json") for e in c.evaluations(done)] == raw_evs

    sols = c.solutions(done)
    assert [s.model_dump() for s in sols] == server.raw.get(f"/studies/{done}/solutions"
                                                            ).json()["data"]

    pol = c.policy(done)
    assert isinstance(pol, Policy) and pol.version == st.policy_version == 2
    served = server.raw.get(f"/policy/{done}", params={"context": "0.7"}).json()
    pred = pol.predict([0.7])
    assert float(pred.mean[0]) == pytest.approx(served["variables"]["z"], abs=1e-12)
    assert float(pred.std[0]) == pytest.approx(served["std"]["z"], abs=1e-12)
    assert c.policy(done, version=1).version == 1
    with pytest.raises(cc.NotFound, match="version 9"):
        c.policy(done, version=9)

    summary = c.summary(done)
    values = [e["value"] for e in raw_evs if e["value"] is not None]
    assert summary.best is not None and summary.best.value == min(values)  # minimize
    assert [s.model_dump() for s in summary.solutions] == [s.model_dump() for s in sols]
    c.close()


@pytest.mark.timeout(120)
def test_download_writes_what_the_endpoints_serve(server: Server, done: str,
                                                  tmp_path: Path) -> None:
    endpoints = {"policy.json": "/policy", "surrogate.json": "/surrogate",
                 "policy.png": "/plots/policy.png", "summary.json": "/summary"}
    with StudyClient(server.base) as c:
        written = c.download(done, tmp_path / "lib")
    cli = server.cli("download", done, "--out", str(tmp_path / "cli"), "--json")
    assert cli.returncode == 0, cli.stderr
    assert set(json.loads(cli.stdout)) == set(written) == set(endpoints)
    for name, suffix in endpoints.items():
        served = server.raw.get(f"/studies/{done}{suffix}")
        assert served.status_code == 200 and len(served.content) > 0
        assert (tmp_path / "lib" / name).read_bytes() == served.content, name
        assert (tmp_path / "cli" / name).read_bytes() == served.content, name
    # the files are usable as such: the artifact loads, the summary is this study's
    assert Policy.from_json((tmp_path / "lib" / "policy.json").read_text()).study_id == done
    assert json.loads((tmp_path / "lib" / "summary.json").read_text())["study_id"] == done
    assert (tmp_path / "lib" / "policy.png").read_bytes().startswith(b"\x89PNG")


@pytest.mark.timeout(120)
def test_client_lifecycle_and_conflicts(server: Server) -> None:
    c = StudyClient(server.base, token=TOKEN)
    st = c.submit(LONG_SPEC)  # a mapping: sent as JSON
    assert st.name == "long" and st.status in ("queued", "running")
    paused = c.pause(st.id)
    assert paused.status == "paused"
    assert c.wait(st.id, progress=False).status == "paused"  # a watch ends on paused
    with pytest.raises(cc.Conflict, match="cannot pause a study that is paused") as info:
        c.pause(st.id)
    assert info.value.status_code == 409
    # paused within its first context (4 evaluations of ≥ 0.6 s): no policy yet, 409
    assert c.get(st.id).policy_version == 0
    with pytest.raises(cc.Conflict, match="no policy yet"):
        c.policy(st.id)
    assert c.resume(st.id).status in ("queued", "running")
    with pytest.raises(cc.Conflict, match="cannot resume"):
        c.resume(st.id)
    assert c.cancel(st.id).status == "cancelled"
    assert c.wait(st.id, progress=False).status == "cancelled"
    with pytest.raises(cc.Conflict, match="cancelled"):
        c.cancel(st.id)
    assert server.raw.get(f"/studies/{st.id}").json()["status"] == "cancelled"
    c.close()


@pytest.mark.timeout(120)
def test_client_errors_are_typed_with_the_servers_message(server: Server, done: str,
                                                          tmp_path: Path) -> None:
    c = StudyClient(server.base, token=TOKEN)
    before = server.raw.get("/studies").json()["count"]
    # 404 on every view, nothing written by download
    for call in (c.get, c.evaluations, c.solutions, c.policy, c.summary, c.pause):
        with pytest.raises(cc.NotFound, match="no study nope") as info:
            call("nope")
        assert info.value.status_code == 404 and isinstance(info.value, httpx.HTTPStatusError)
    with pytest.raises(cc.NotFound):
        c.download("nope", tmp_path / "dl")
    assert not (tmp_path / "dl").exists()

    # 401 with a wrong or missing token, on writes only
    for token in ("wrong", None):
        other = StudyClient(server.base, token=token)
        with pytest.raises(cc.Unauthorized, match="unauthorized"):
            other.submit(TINY_SPEC)
        with pytest.raises(cc.Unauthorized):
            other.cancel(done)
        assert other.get(done).status == "completed"
        other.close()

    # 422: the fields, the same from a YAML file, a mapping (JSON) and a StudySpec-less dict
    raw = server.raw.post("/studies", json=BAD_SPEC).json()
    with pytest.raises(cc.InvalidRequest) as from_yaml:
        c.submit(_write(tmp_path, "bad.yaml", BAD_SPEC))
    with pytest.raises(cc.InvalidRequest) as from_json:
        c.submit(BAD_SPEC)
    for info in (from_yaml, from_json):
        assert info.value.status_code == 422 and info.value.message == raw["detail"]
        assert [e.model_dump() for e in info.value.errors] == raw["errors"]
    assert {"objective.simulations", "variables.0", "outer"} <= {
        e.field for e in from_yaml.value.errors}
    (tmp_path / "syntax.yaml").write_text("name: [a, b\nseed: 1\n")
    with pytest.raises(cc.InvalidRequest, match="not valid YAML.*line 2") as syntax:
        c.submit(tmp_path / "syntax.yaml")
    assert [e.field for e in syntax.value.errors] == ["spec"]
    # 413: the body limit holds for YAML too
    big = tmp_path / "big.yaml"
    big.write_text(yaml.safe_dump({**TINY_SPEC, "name": "x" * (MAX_BODY + 10)}))
    with pytest.raises(cc.PayloadTooLarge, match=f"over {MAX_BODY} bytes"):
        c.submit(big)
    with pytest.raises(cc.ClientError, match="cannot read spec"):
        c.submit(tmp_path / "missing.yaml")
    assert server.raw.get("/studies").json()["count"] == before  # nothing was created
    c.close()


def test_unreachable_server_after_retries() -> None:
    url = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    c = StudyClient(url, retries=2, backoff=0.2)
    for call in (lambda: c.get("x"), lambda: c.cancel("x")):  # a refused write was never sent
        t0 = time.monotonic()
        with pytest.raises(cc.Unreachable, match=f"cannot reach the ctx service at {url}"):
            call()
        assert time.monotonic() - t0 >= 0.2 + 0.4  # both backoffs were waited
    assert issubclass(cc.Unreachable, httpx.TransportError)
    c.close()
    for bad in ("localhost:8000", "ftp://host", "http://:80"):
        with pytest.raises(cc.ClientError, match="URL"):
            StudyClient(bad)


class _Peer(BaseHTTPRequestHandler):
    """Not the ctx API: a peer that fails every request (``mode`` 503, or no answer), to count
    the HTTP layer's attempts."""

    mode = "503"
    hits: list[str] = []

    def _answer(self) -> None:
        self.hits.append(self.command)
        if self.mode == "hang":
            time.sleep(1.0)
            return
        body = b'{"detail": "overloaded"}'
        self.send_response(503)
        self.send_header("content-type", "application/json")
        self.send_header("content-length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    do_GET = do_POST = _answer

    def log_message(self, *args: object) -> None:
        pass


@pytest.mark.parametrize("mode", ["503", "hang"])
def test_retries_only_idempotent_calls(mode: str) -> None:
    _Peer.mode, _Peer.hits = mode, []
    peer = ThreadingHTTPServer(("127.0.0.1", 0), _Peer)
    threading.Thread(target=peer.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{peer.server_address[1]}"
    expected = cc.ServerError if mode == "503" else cc.Unreachable
    try:
        c = StudyClient(url, retries=2, backoff=0.01, timeout=0.3)
        with pytest.raises(expected, match="overloaded" if mode == "503" else "timed out"):
            c.get("x")
        assert _Peer.hits == ["GET"] * 3
        _Peer.hits.clear()
        with pytest.raises(expected):
            c.pause("x")  # sent once: a write is not repeated
        assert _Peer.hits == ["POST"]
        _Peer.hits.clear()
        p = cc.PolicyClient(url, "x", retries=1, timeout=0.3)
        with pytest.raises(expected):
            p.weights_many([[0.5]])  # POST /policy is a read: retried
        assert _Peer.hits == ["POST"] * 2
        c.close()
        p.close()
    finally:
        peer.shutdown()
        peer.server_close()


def test_policy_client_on_the_shared_layer(server: Server, done: str) -> None:
    with cc.PolicyClient(server.base, done) as p:
        one = p.weights([0.7])
        assert one == server.raw.get(f"/policy/{done}", params={"context": "0.7"}).json()
        assert p.weights_many([[0.7], [1.5]])[0] == one
        assert p.version() == 2 and p.artifact(version=1)["version"] == 1
        local = p.local()
        assert float(local.predict([0.7]).mean[0]) == pytest.approx(one["variables"]["z"],
                                                                     abs=1e-12)
        assert local.mean([0.7]).tolist() == local.predict([0.7]).mean.tolist()
        assert local.refresh() is False
    with pytest.raises(httpx.HTTPStatusError), cc.PolicyClient(server.base, "nope") as p:
        p.weights([0.7])  # still an httpx.HTTPStatusError, now a typed NotFound


# -- YAML bodies over REST -------------------------------------------------------------------
def test_yaml_body_validates_like_json(server: Server) -> None:
    as_json = server.raw.post("/studies", json=BAD_SPEC)
    assert as_json.status_code == 422
    for media in YAML_TYPES:
        r = server.raw.post("/studies", content=yaml.safe_dump(BAD_SPEC),
                            headers={"content-type": f"{media}; charset=utf-8"})
        assert r.status_code == 422 and r.json() == as_json.json(), media
    r = server.raw.post("/studies", content=b"name: [a\n",
                        headers={"content-type": "application/yaml"})
    assert r.status_code == 422
    assert r.json()["errors"][0]["field"] == "spec" and "line 2, column 1" in r.json()["detail"]
    bomb = "a: &a [x, x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{k}: &{k} [{', '.join([f'*{j}'] * 10)}]\n" for j, k in zip("abcdefg", "bcdefgh",
                                                                    strict=True))
    r = server.raw.post("/studies", content=bomb, headers={"content-type": "text/yaml"})
    assert r.status_code == 422 and "more than 100000 nodes" in r.json()["detail"]
    # the README's curl: examples/synthetic.yaml as it is
    example = ROOT / "examples" / "synthetic.yaml"
    ok = server.raw.post("/studies", content=example.read_bytes(),
                         headers={"content-type": "application/yaml"})
    assert ok.status_code == 201, ok.text
    stored = server.raw.get(f"/studies/{ok.json()['id']}").json()["spec"]
    assert stored == StudySpec.from_yaml(example).model_dump(mode="json")
    assert server.raw.post(f"/studies/{ok.json()['id']}/cancel").status_code == 200
    unauth = httpx.post(f"{server.base}/studies", content=yaml.safe_dump(TINY_SPEC),
                        headers={"content-type": "application/yaml"})
    assert unauth.status_code == 401


# -- the ctx commands ------------------------------------------------------------------------
@pytest.mark.timeout(180)
def test_cli_submit_watch_and_views(server: Server, spec_file: Path) -> None:
    out = server.cli("submit", str(spec_file), "--watch", "--json")
    assert out.returncode == 0, out.stderr
    final = json.loads(out.stdout)
    sid = final["id"]
    raw = server.raw.get(f"/studies/{sid}").json()
    assert final["status"] == raw["status"] == "completed"
    assert final["progress"] == raw["progress"]
    # stderr is a pipe: plain progress lines, the last one the final state
    lines = [ln for ln in out.stderr.splitlines() if " evaluations " in ln]
    assert lines and lines[-1].startswith("tiny completed")
    total = raw["progress"]["evaluations_total"]
    assert f"evaluations {total}/{total}" in lines[-1]

    studies = server.cli("studies", "--json")
    assert studies.returncode == 0
    assert [s["id"] for s in json.loads(studies.stdout)] == [
        s["id"] for s in server.raw.get("/studies", params={"limit": 1000}).json()["data"]]
    table = server.cli("studies")
    assert table.returncode == 0 and sid in table.stdout and "completed" in table.stdout

    status = server.cli("status", sid)
    assert status.returncode == 0 and f"study {sid} (tiny): completed" in status.stdout
    status = server.cli("status", sid, "--json")
    assert json.loads(status.stdout) == server.raw.get(f"/studies/{sid}").json()

    served = server.raw.get(f"/policy/{sid}", params={"context": "0.7"}).json()
    pol = server.cli("policy", sid, "--context", "0.7", "--json")
    assert pol.returncode == 0, pol.stderr
    answer = json.loads(pol.stdout)
    assert set(answer) == set(served)
    assert answer["policy_version"] == served["policy_version"] == 2
    assert answer["variables"]["z"] == pytest.approx(served["variables"]["z"], abs=1e-12)
    assert answer["std"]["z"] == pytest.approx(served["std"]["z"], abs=1e-12)
    text = server.cli("policy", sid, "--context", "0.7")
    assert text.returncode == 0
    assert f"z = {served['variables']['z']:.6g} ± {served['std']['z']:.3g}" in text.stdout
    v1 = server.cli("policy", sid, "--context", "0.7", "--version", "1", "--json")
    pinned = server.raw.get(f"/policy/{sid}", params={"context": "0.7", "version": 1}).json()
    assert json.loads(v1.stdout)["variables"]["z"] == pytest.approx(pinned["variables"]["z"],
                                                                     abs=1e-12)


@pytest.mark.timeout(180)
def test_cli_errors_exit_codes_and_messages(server: Server, done: str, tmp_path: Path) -> None:
    bad = server.cli("submit", str(_write(tmp_path, "bad.yaml", BAD_SPEC)))
    assert bad.returncode == 2
    raw = server.raw.post("/studies", json=BAD_SPEC).json()
    for e in raw["errors"]:  # every field error, one a line
        assert f"  {e['field']}: {e['message']}" in bad.stderr.splitlines()
    bad_json = server.cli("submit", str(tmp_path / "bad.yaml"), "--json")
    assert bad_json.returncode == 2
    assert json.loads(bad_json.stdout)["error"] == {"message": raw["detail"],
                                                    "status_code": 422,
                                                    "errors": raw["errors"]}
    (tmp_path / "syntax.yaml").write_text("name: [a\n")
    syntax = server.cli("submit", str(tmp_path / "syntax.yaml"))
    assert syntax.returncode == 2 and "spec: not valid YAML" in syntax.stderr
    missing = server.cli("submit", str(tmp_path / "nope.yaml"))
    assert missing.returncode == 2 and missing.stderr.startswith("error: no spec file")

    wrong = server.cli("cancel", done, token="wrong")
    assert wrong.returncode == 5 and "error: unauthorized (401)" in wrong.stderr
    none = server.cli("submit", str(_write(tmp_path, "ok.yaml", TINY_SPEC)), token=None)
    assert none.returncode == 5
    unknown = server.cli("status", "nope")
    assert unknown.returncode == 6 and "error: no study nope (404)" in unknown.stderr
    assert server.cli("download", "nope", "--out", str(tmp_path / "d")).returncode == 6
    conflict = server.cli("pause", done)
    assert conflict.returncode == 7
    assert "cannot pause a study that is completed" in conflict.stderr
    badctx = server.cli("policy", done, "--context", "a,b")
    assert badctx.returncode == 2 and "comma-separated list of numbers" in badctx.stderr
    wrongdim = server.cli("policy", done, "--context", "0.5,1")
    assert wrongdim.returncode == 2 and "context must have 1 values" in wrongdim.stderr
    gone = server.cli("status", done, "--url", f"http://127.0.0.1:{free_port()}")
    assert gone.returncode == 8 and "cannot reach the ctx service" in gone.stderr
    badurl = server.cli("status", done, "--url", "localhost:8000")
    assert badurl.returncode == 2 and "is not an http:// or https:// URL" in badurl.stderr
    for out in (bad, syntax, missing, wrong, unknown, conflict, badctx, gone, badurl):
        assert out.stderr.startswith("error: "), out.stderr


@pytest.mark.timeout(180)
def test_cli_lifecycle_and_outcome_codes(server: Server, tmp_path: Path) -> None:
    sub = server.cli("submit", str(_write(tmp_path, "long.yaml", LONG_SPEC)), "--json")
    assert sub.returncode == 0, sub.stderr
    sid = json.loads(sub.stdout)["id"]
    paused = server.cli("pause", sid, "--json")
    assert paused.returncode == 0 and json.loads(paused.stdout)["status"] == "paused"
    assert server.cli("status", sid, "--watch").returncode == 4  # a paused study ends a watch
    resumed = server.cli("resume", sid)
    assert resumed.returncode == 0 and f"study {sid} (long): " in resumed.stdout
    assert server.raw.get(f"/studies/{sid}").json()["status"] in ("queued", "running")
    running = server.cli("status", sid)
    assert running.returncode == 0  # reported, not finished
    # Ctrl-C in a watch: a message, 130, and the study keeps running on the server
    watch = subprocess.Popen([CTX, "status", sid, "--watch"], cwd=ROOT,
                             env={**os.environ, "CTX_URL": server.base},
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             preexec_fn=default_sigint)
    try:
        assert watch.stderr.readline().startswith("long ")  # the first progress line
        watch.send_signal(signal.SIGINT)
        _, err = watch.communicate(timeout=30)
    finally:
        if watch.poll() is None:
            watch.kill()
    assert watch.returncode == 130 and "interrupted" in err and "Traceback" not in err, err
    assert server.raw.get(f"/studies/{sid}").json()["status"] in ("queued", "running")
    cancelled = server.cli("cancel", sid)
    assert cancelled.returncode == 0 and "cancelled" in cancelled.stdout
    assert server.raw.get(f"/studies/{sid}").json()["status"] == "cancelled"
    assert server.cli("status", sid).returncode == 3
    assert server.cli("cancel", sid).returncode == 7

    failing = server.cli("submit", str(_write(tmp_path, "failing.yaml", FAILING_SPEC)),
                         "--watch")
    assert failing.returncode == 1, failing.stderr
    fid = failing.stderr.split("submitted study ")[1].split()[0]
    raw = server.raw.get(f"/studies/{fid}").json()
    assert raw["status"] == "failed" and raw["error"]
    assert f"error: {raw['error']}" in failing.stdout
    assert server.cli("status", fid).returncode == 1


@pytest.mark.timeout(60)
def test_cli_watch_on_a_terminal_draws_the_bar(server: Server, done: str) -> None:
    master, slave = pty.openpty()
    env = {**os.environ, "CTX_URL": server.base, "TERM": "xterm", "COLUMNS": "120"}
    proc = subprocess.Popen([CTX, "status", done, "--watch"], cwd=ROOT, env=env,
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=slave)
    os.close(slave)
    chunks = []
    while True:
        try:
            chunk = os.read(master, 4096)
        except OSError:  # EIO: the child closed the terminal
            break
        if not chunk:
            break
        chunks.append(chunk)
    os.close(master)
    stdout = proc.communicate(timeout=30)[0].decode()
    seen = b"".join(chunks).decode(errors="replace")
    total = server.raw.get(f"/studies/{done}").json()["progress"]["evaluations_total"]
    assert proc.returncode == 0 and "completed" in stdout
    assert "━" in seen and f"{total}/{total}" in seen and "Traceback" not in seen


@pytest.mark.timeout(180)
def test_watch_when_the_server_goes_away(db_url: str, tmp_path: Path) -> None:  # noqa: F811
    with _server(db_url, tmp_path / "serve.log") as server:
        env = {**os.environ, "CTX_URL": server.base, "CTX_API_TOKEN": TOKEN}
        watch = subprocess.Popen([CTX, "submit", str(_write(tmp_path, "long.yaml", LONG_SPEC)),
                                  "--watch"], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True)
        try:
            first = watch.stderr.readline()  # "submitted study ..."
            assert first.startswith("submitted study "), first
            progress = watch.stderr.readline()
            assert progress.startswith("long ") and " evaluations " in progress, progress
            sid = first.split()[2]
            assert server.raw.get(f"/studies/{sid}").json()["status"] in ("queued", "running")
            os.killpg(server.proc.pid, signal.SIGKILL)  # the server goes away mid-watch
            server.proc.wait(10)
            stdout, rest = watch.communicate(timeout=60)
        finally:
            if watch.poll() is None:
                watch.kill()
    assert watch.returncode == 8, rest
    assert "error: cannot reach the ctx service at " + server.base in rest
    assert "Traceback" not in rest + stdout
