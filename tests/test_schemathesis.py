"""Schemathesis against the OpenAPI document of a real ``ctx serve`` on 127.0.0.1.

Every operation, schemathesis' default checks (no 5xx, documented status codes, responses that
match their schema, content types, rejection of schema-invalid data, ...), a bounded number of
examples and a fixed seed. Two checks are left out, for reasons the OpenAPI document cannot
express (docs/reliability.md): ``positive_data_acceptance`` (a spec valid by the JSON schema
can still be refused: ``low < high``, a registered objective name, ``initial <= iterations``)
and ``allow_header_conformance`` (Starlette's 405 lists only the first route's methods for a path
served by two routes). The dashboard's routes belong to another module and are excluded here.
``negative_data_rejection`` also counts 413 as a rejection: a body over ``CTX_MAX_BODY_BYTES``
(e.g. a ``POST /policy`` batch over its ``maxItems``, 1.4 MB) is refused with the documented
413 before it is parsed, which schemathesis' default list of rejection codes leaves out.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
from service_fixtures import (  # noqa: F401
    CTX,
    free_port,
    process_group,
    start_process,
    wait_serving,
)

SCHEMATHESIS = str(Path(sys.executable).with_name("schemathesis"))
MAX_EXAMPLES = 25
#: schemathesis' default rejection codes for schema-invalid data, and 413 (see above)
REJECTIONS = (400, 401, 403, 404, 405, 406, 409, 413, 415, 422, 428, 429)


@pytest.mark.timeout(240)
def test_openapi_fuzzing_finds_nothing(tmp_path: Path, process_group) -> None:  # noqa: F811
    if not Path(SCHEMATHESIS).exists():
        pytest.fail("schemathesis is not installed (pip install -e '.[dev]')")
    port = free_port()
    env = {"CTX_DATABASE_URL": f"sqlite:///{tmp_path / 'fuzz.db'}", "CTX_WORKERS": "0",
           "CTX_RESUME_ON_START": "false"}
    process_group.append(start_process([CTX, "serve", "--port", str(port), "--log-level",
                                        "warning"], env, tmp_path / "serve.log"))
    base = f"http://127.0.0.1:{port}"
    wait_serving(base, tmp_path / "serve.log")
    config = tmp_path / "schemathesis.toml"
    config.write_text('[checks.negative_data_rejection]\nexpected-statuses = ['
                      + ", ".join(f'"{c}"' for c in REJECTIONS) + "]\n")
    out = subprocess.run(
        [SCHEMATHESIS, "--config-file", str(config), "run", f"{base}/openapi.json",
         "--max-examples", str(MAX_EXAMPLES), "--seed", "20240601", "--workers", "1",
         "--exclude-checks", "positive_data_acceptance,allow_header_conformance",
         "--exclude-tag", "dashboard", "--no-color"],
        cwd=tmp_path, capture_output=True, text=True, timeout=200)
    report = out.stdout + out.stderr
    assert out.returncode == 0, report[-6000:]
    cases = re.search(r"(\d+) generated", report)
    assert cases and int(cases.group(1)) > 100, report[-3000:]
    print(f"schemathesis: {cases.group(0)} test cases")  # figure for docs/reliability.md
    serve_log = (tmp_path / "serve.log").read_text()
    assert "Traceback" not in serve_log, serve_log[-3000:]
