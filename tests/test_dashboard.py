"""The web dashboard in a real headless Chromium, against a real server running real studies.

One uvicorn server (SQLite, batches in the orchestrator thread, a write token) runs two studies:
``done`` (2-D ``synthetic.nonsmooth``, small, completes: heat maps, try-it, screenshots) and
``long`` (many inner iterations: still running when the test presses pause). Chromium is
Debian's ``/usr/bin/chromium`` (``CTX_TEST_CHROMIUM`` names another) driven by Playwright, never
a browser Playwright downloads; under ``CI=true`` a missing browser or Playwright FAILS the
browser tests, elsewhere they are skipped. Screenshots go to ``$CTX_SCREENSHOTS`` when set
(``CTX_SCREENSHOTS=docs/screenshots`` refreshes the README's), else to a temporary directory, so
that a test run leaves the working tree clean.
"""

from __future__ import annotations

import json
import os
import re
import sqlite3
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest
import uvicorn
from service_fixtures import fail_or_skip, free_port

from ctxcore.policy import Policy
from services.api.dashboard import STATIC_DIR, STATIC_FILES
from services.api.main import create_app
from services.api.settings import Settings

CHROMIUM = os.environ.get("CTX_TEST_CHROMIUM", "/usr/bin/chromium")  # Debian's chromium
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync"]
TOKEN = "dash-secret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
SCREENSHOTS = Path(os.environ["CTX_SCREENSHOTS"]).resolve() if os.environ.get("CTX_SCREENSHOTS") \
    else Path(tempfile.gettempdir()) / "ctx-screenshots"
VIEWPORT = {"width": 1280, "height": 800}

DONE_SPEC = {
    "name": "nonsmooth-2d",
    "objective": {"name": "synthetic.nonsmooth", "simulations": 1, "batch_size": 1},
    "contexts": [{"name": "t1", "low": -5.0, "high": 5.0}, {"name": "t2", "low": -10.0,
                                                              "high": 10.0}],
    "variables": [{"name": "z1", "low": -5.0, "high": 10.0}, {"name": "z2", "low": 0.0,
                                                                "high": 15.0}],
    "outer": {"iterations": 3, "initial": 2},
    "inner": {"iterations": 2, "initial": 5},
    "seed": 1,
}
DONE_EVALUATIONS = 5 + 3 * 2  # two pages of the evaluations table (10 a page)
LONG_SPEC = {
    "name": "quadratic-long",
    "objective": {"name": "synthetic.quadratic1d", "simulations": 1, "batch_size": 1},
    "contexts": [{"name": "t", "low": 0.0, "high": 2.0}],
    "variables": [{"name": "z", "low": -1.0, "high": 2.0}],
    "outer": {"iterations": 3, "initial": 1},
    "inner": {"iterations": 60, "initial": 2},
    "seed": 2,
}

LINE_SPEC = {
    "name": "quadratic-1d",
    "objective": {"name": "synthetic.quadratic1d", "simulations": 1, "batch_size": 1},
    "contexts": [{"name": "t", "low": 0.0, "high": 2.0}],
    "variables": [{"name": "z", "low": -1.0, "high": 2.0}],
    "outer": {"iterations": 2, "initial": 1},
    "inner": {"iterations": 2, "initial": 2},
    "seed": 4,
}


@dataclass
class Server:
    url: str
    db: Path
    http: httpx.Client
    done_id: str
    long_id: str
    line_id: str

    def status_in_db(self, study_id: str) -> str:
        with sqlite3.connect(self.db) as conn:
            return conn.execute("SELECT status FROM studies WHERE id = ?",
                                (study_id,)).fetchone()[0]

    def wait(self, study_id: str, statuses: tuple[str, ...], timeout: float = 60.0) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            body = self.http.get(f"/studies/{study_id}").json()
            if body["status"] in statuses:
                return body
            assert time.monotonic() < deadline, f"study still {body['status']}: {body}"
            time.sleep(0.2)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """A real uvicorn server on a free port of 127.0.0.1 with the two studies submitted."""
    db = tmp_path_factory.mktemp("dashboard") / "ctx.db"
    settings = Settings(database_url=f"sqlite:///{db}", workers=0, lease_ttl=5.0,
                        policy_cache_ttl=0.1, api_token=TOKEN, policy_token=None)
    port = free_port()
    srv = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port,
                                        log_level="warning"))
    thread = threading.Thread(target=srv.run, name="uvicorn-dashboard", daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not srv.started:
        assert thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.05)
    url = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=url, timeout=10) as http:
            ids = []
            for spec in (DONE_SPEC, LONG_SPEC, LINE_SPEC):  # newest last
                r = http.post("/studies", json=spec, headers=AUTH)
                assert r.status_code == 201, r.text
                ids.append(r.json()["id"])
            yield Server(url, db, http, *ids)
            # leave nothing running: a study still active is cancelled
            for sid in ids:
                if http.get(f"/studies/{sid}").json()["status"] in ("queued", "running",
                                                                    "paused"):
                    http.post(f"/studies/{sid}/cancel", headers=AUTH)
    finally:
        srv.should_exit = True
        thread.join(30)


def _require_browser() -> None:
    reason = None
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError as exc:
        reason = f"playwright is not installed ({exc}); pip install playwright"
    if reason is None and not os.access(CHROMIUM, os.X_OK):
        reason = f"{CHROMIUM} is missing (apt-get install chromium)"
    if reason is not None:
        fail_or_skip(reason)


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    _require_browser()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def page(browser) -> Iterator[object]:
    """A fresh page; an uncaught JavaScript error on it fails the test."""
    context = browser.new_context(viewport=VIEWPORT)
    pg = context.new_page()
    pg.set_default_timeout(20_000)
    errors: list[str] = []
    pg.on("pageerror", lambda exc: errors.append(str(exc)))
    yield pg
    context.close()
    assert not errors, f"JavaScript errors: {errors}"


def _screenshot(pg, name: str) -> None:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    pg.screenshot(path=str(SCREENSHOTS / name))


# -- lifecycle first: the long study is cancelled early, the others then run alone
def test_pause_resume_cancel_from_the_study_page(server: Server, page) -> None:
    sid = server.long_id
    server.wait(sid, ("running",), timeout=30)
    # the studies page, left open in its own window (a background tab's timers are throttled)
    window = page.context.browser.new_context(viewport=VIEWPORT)
    studies = window.new_page()
    studies.goto(server.url + "/")
    row = f'#studies tbody tr[data-id="{sid}"]'
    studies.wait_for_selector(f'{row} .badge[data-status="running"]')
    page.goto(f"{server.url}/ui/studies/{sid}")
    page.wait_for_selector('#status .badge[data-status="running"]')
    assert page.locator("#pause").is_enabled() and page.locator("#resume").is_disabled()

    # a token is configured: pause asks for it; a wrong one is refused and asked again
    page.click("#pause")
    page.wait_for_selector("#token-dialog[open]")
    assert "requires a token" in page.locator("#token-dialog .msg").inner_text()
    page.fill("#token-input", "wrong")
    page.click("#token-ok")
    page.wait_for_function("document.querySelector('#token-dialog .msg').textContent"
                           ".includes('refused')")
    page.fill("#token-input", TOKEN)
    page.click("#token-ok")
    page.wait_for_selector('#status .badge[data-status="paused"]')
    assert server.status_in_db(sid) == "paused"
    assert page.locator("#resume").is_enabled() and page.locator("#pause").is_disabled()
    studies.wait_for_selector(f'{row} .badge[data-status="paused"]', timeout=20_000)
    window.close()

    # resume: the stored token is reused; the page follows the study back to running
    page.click("#resume")
    page.wait_for_selector('#status .badge[data-status="running"]')
    assert server.status_in_db(sid) in ("queued", "running")
    assert not page.locator("#token-dialog[open]").count()

    page.once("dialog", lambda d: d.accept())  # "Cancel this study?"
    page.click("#cancel")
    page.wait_for_selector('#status .badge[data-status="cancelled"]')
    assert server.status_in_db(sid) == "cancelled"
    assert page.locator("#cancel").is_disabled()


# -- the server side, no browser -------------------------------------------------------------
def test_files_are_served_by_the_app_without_any_external_url(server: Server) -> None:
    js = server.http.get("/ui/vendor/plotly.min.js")
    assert js.status_code == 200 and "javascript" in js.headers["content-type"]
    assert len(js.content) > 1_000_000 and b"plotly" in js.content[:2000].lower()
    for path in ("/", f"/ui/studies/{server.done_id}", f"/ui/studies/{server.done_id}/try"):
        r = server.http.get(path)
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        refs = re.findall(r'(?:src|href)="([^"]+)"', r.text)
        assert refs and all(ref.startswith(("/", "#", "data:")) for ref in refs), refs
        for ref in refs:
            if ref.startswith("/ui/"):
                assert server.http.get(ref).status_code == 200, ref
    for name in sorted(p.name for p in STATIC_DIR.iterdir()):
        text = (STATIC_DIR / name).read_text()
        assert not re.search(r"https?://", text), f"{name} refers to an external URL"
    assert server.http.get("/ui/static/nope.js").status_code == 404
    assert server.http.get("/ui/static/..%2Fdashboard.py").status_code == 404


def test_static_files_are_gzipped_when_accepted(server: Server) -> None:
    """``Accept-Encoding: gzip``: a gzip body a fraction of the file's size that decompresses
    to the file; without it, the file itself."""
    import gzip

    from services.api.dashboard import plotly_js, static_file

    files = {"/ui/vendor/plotly.min.js": plotly_js(), "/": static_file("index.html"),
             "/ui/static/" + sorted(STATIC_FILES)[0]: static_file(sorted(STATIC_FILES)[0])}
    for path, file in files.items():
        raw = file.read_bytes()
        with server.http.stream("GET", path, headers={"Accept-Encoding": "gzip"}) as r:
            body = b"".join(r.iter_raw())  # as sent, not decoded
        assert r.status_code == 200, path
        assert r.headers["content-encoding"] == "gzip" and "Accept-Encoding" in r.headers["vary"]
        assert int(r.headers["content-length"]) == len(body)
        assert gzip.decompress(body) == raw, path
        if path.endswith("plotly.min.js"):
            assert len(raw) > 4_000_000 and len(body) < 0.4 * len(raw), (len(raw), len(body))
            assert r.headers["cache-control"] == "public, max-age=3600"
            assert "javascript" in r.headers["content-type"]
        for refused in ("identity", "gzip;q=0"):
            with server.http.stream("GET", path, headers={"Accept-Encoding": refused}) as plain:
                sent = b"".join(plain.iter_raw())
            assert "content-encoding" not in plain.headers and sent == raw, (path, refused)


def test_policy_grid_is_the_numpy_policy_on_a_grid(server: Server) -> None:
    server.wait(server.done_id, ("completed",))
    sid = server.done_id
    grid = server.http.get(f"/studies/{sid}/policy/grid?n=7").json()
    policy = Policy.from_json(json.dumps(server.http.get(f"/studies/{sid}/policy").json()))
    assert grid["study_id"] == sid and grid["policy_version"] == policy.version == 3
    t1, t2 = np.asarray(grid["axes"]["t1"]), np.asarray(grid["axes"]["t2"])
    assert t1.tolist() == np.linspace(-5, 5, 7).tolist() and len(t2) == 7
    pred = policy.predict(np.array([[a, b] for b in t2 for a in t1]))
    for i, name in enumerate(("z1", "z2")):
        np.testing.assert_allclose(np.asarray(grid["mean"][name]).ravel(), pred.mean[:, i],
                                   rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(grid["std"][name]).ravel(), pred.std[:, i],
                                   rtol=0, atol=1e-12)
    thetas, zs = policy.solutions
    assert grid["samples"] == {"contexts": thetas.tolist(), "variables": zs.tolist()}
    assert grid["fixed"] == {}
    assert server.http.get(f"/studies/{sid}/policy/grid?n=1").status_code == 422
    assert server.http.get("/studies/nope/policy/grid").status_code == 404


# -- pages ---------------------------------------------------------------------------------
def test_studies_page_lists_every_study_newest_first(server: Server, page) -> None:
    server.wait(server.done_id, ("completed",))
    page.goto(server.url + "/")
    rows = page.locator("#studies tbody tr")
    page.wait_for_selector(f'#studies tbody tr[data-id="{server.done_id}"]')
    assert rows.count() == 3
    assert [rows.nth(i).get_attribute("data-id") for i in range(3)] == [
        server.line_id, server.long_id, server.done_id]
    done = page.locator(f'#studies tbody tr[data-id="{server.done_id}"]')
    done.locator('.badge[data-status="completed"]').wait_for()
    body = server.http.get(f"/studies/{server.done_id}").json()
    assert done.locator("td").nth(1).inner_text() == "synthetic.nonsmooth"
    assert done.locator(".progress").inner_text().split() == ["outer", "3/3", "inner", "2/2"]
    assert done.locator(".runs").inner_text() == f"{DONE_EVALUATIONS}/{DONE_EVALUATIONS}"
    assert float(done.locator(".best").inner_text()) == pytest.approx(body["best_value"],
                                                                      rel=1e-3)
    _screenshot(page, "studies.png")
    done.locator("a").click()
    page.wait_for_url(f"**/ui/studies/{server.done_id}")


def test_study_page_shows_progress_heat_maps_convergence_and_evaluations(server: Server,
                                                                         page) -> None:
    sid = server.done_id
    server.wait(sid, ("completed",))
    page.goto(f"{server.url}/ui/studies/{sid}")
    page.wait_for_selector('#status .badge[data-status="completed"]')
    assert "evaluations 11/11" in page.locator("#progress").inner_text()
    assert all(page.locator(f"#{b}").is_disabled() for b in ("pause", "resume", "cancel"))

    # one rendered heat map per output, from the grid endpoint, sampled contexts marked
    for i, name in enumerate(("z1", "z2")):
        div = f"#policy-{i}"
        page.wait_for_selector(f"{div} .heatmaplayer image")
        trace = page.evaluate(f"""() => {{
            const d = document.querySelector('{div}').data;
            return {{type: d[0].type, rows: d[0].z.length, cols: d[0].z[0].length,
                     z00: d[0].z[0][0], samples: d[1].x.length}}; }}""")
        grid = server.http.get(f"/studies/{sid}/policy/grid?n=41").json()
        assert trace == {"type": "heatmap", "rows": 41, "cols": 41,
                         "z00": grid["mean"][name][0][0], "samples": 3}
    # hover shows θ, μ and σ
    box = page.locator("#policy-0 .nsewdrag").first.bounding_box()
    page.mouse.move(box["x"] + box["width"] * 0.3, box["y"] + box["height"] * 0.6)
    page.wait_for_function("document.querySelector('#policy-0 .hoverlayer').textContent"
                           ".includes('σ=')", timeout=5000)
    hover = page.locator("#policy-0 .hoverlayer").text_content()
    assert all(s in hover for s in ("t1=", "t2=", "μ=", "σ=")), hover

    # convergence: every evaluation, coloured by outer iteration
    conv = page.evaluate("""() => {
        const d = document.getElementById('convergence').data[0];
        return {n: d.x.length, colors: [...new Set(d.marker.color)]}; }""")
    assert conv == {"n": DONE_EVALUATIONS, "colors": [1, 2, 3]}
    assert page.locator("#solutions tbody tr").count() == 3

    # the evaluations table, paged by 10, with per-run metrics
    evs = server.http.get(f"/studies/{sid}/evaluations").json()["data"]
    head = page.locator("#evaluations thead th").all_inner_texts()
    assert "noiseless" in head and "J" in head
    rows = page.locator("#evaluations tbody tr")
    assert rows.count() == 10
    j_col = head.index("J")
    first_j = float(rows.nth(0).locator("td").nth(j_col).inner_text())
    assert first_j == pytest.approx(evs[0]["value"], rel=1e-5)
    assert page.locator("#artifact-link").get_attribute("href") == f"/studies/{sid}/policy"
    _screenshot(page, "study.png")
    page.click("#next")
    assert rows.count() == DONE_EVALUATIONS - 10
    assert page.locator("#page-info").inner_text().startswith("11–11 of 11")
    assert page.locator("#next").is_disabled()


def test_try_page_answers_like_the_policy_endpoint(server: Server, page) -> None:
    sid = server.done_id
    server.wait(sid, ("completed",))
    page.goto(f"{server.url}/ui/studies/{sid}/try")
    page.wait_for_selector("#ctx-1")
    for context, in_domain in (([1.5, -2.5], True), ([7.0, 0.25], False)):
        page.fill("#ctx-0", str(context[0]))
        page.fill("#ctx-1", str(context[1]))
        page.click("#submit")
        page.wait_for_function(
            "(want) => document.getElementById('request').textContent.endsWith(want)",
            arg=f"context={context[0]},{context[1]}")
        expected = server.http.get(f"/policy/{sid}?context={context[0]},{context[1]}").json()
        assert expected["in_domain"] is in_domain
        assert page.locator("#in-domain").get_attribute("data-value") == str(in_domain).lower()
        for name in ("z1", "z2"):
            row = page.locator(f'#try-table tr[data-variable="{name}"]')
            assert float(row.locator(".value").get_attribute("data-value")) == \
                expected["variables"][name]
            assert float(row.locator(".std").get_attribute("data-value")) == \
                expected["std"][name]
        # the policy plot marks the context asked for
        mark = page.evaluate("() => document.getElementById('try-plot').data.at(-1)")
        assert (mark["x"], mark["y"]) == ([context[0]], [context[1]])
        if in_domain:
            _screenshot(page, "try.png")
    page.select_option("#plot-variable", "1")
    page.wait_for_function("document.getElementById('try-plot').layout.title.text"
                           ".startsWith('z2')")
    assert page.evaluate("() => document.getElementById('try-plot').data[0].type") == "heatmap"


def test_one_context_dimension_is_a_line_with_its_band(server: Server, page) -> None:
    sid = server.line_id
    server.wait(sid, ("completed",))
    page.goto(f"{server.url}/ui/studies/{sid}")
    page.wait_for_selector("#policy-0 .scatterlayer .trace")
    grid = server.http.get(f"/studies/{sid}/policy/grid?n=41").json()
    traces = page.evaluate("""() => document.querySelector('#policy-0').data.map(
        (t) => ({type: t.type, fill: t.fill || null, n: t.x.length, y: t.y}))""")
    assert [(t["type"], t["fill"], t["n"]) for t in traces] == [
        ("scatter", None, 41), ("scatter", "tonexty", 41), ("scatter", None, 41),
        ("scatter", None, 2)]
    mu, sd = np.asarray(grid["mean"]["z"]), np.asarray(grid["std"]["z"])
    np.testing.assert_allclose(traces[2]["y"], mu, rtol=0, atol=0)
    np.testing.assert_allclose(traces[1]["y"], mu + 2 * sd, rtol=1e-12)
    np.testing.assert_allclose(traces[0]["y"], mu - 2 * sd, rtol=1e-12)
    assert traces[3]["y"] == [z[0] for z in grid["samples"]["variables"]]
    assert page.locator("#solutions tbody tr").count() == 2
