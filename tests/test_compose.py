"""``docker-compose.yml`` checked against what the README promises and the code provides
(Docker cannot run here, so the file is parsed with PyYAML): the services, their commands
(parsed by the real ``ctx`` CLI without running them), the ``CTX_*`` variables (each a field of
:class:`services.api.settings.Settings`), ports, hosts and start order."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
import typer.main
import yaml

from services.api.settings import Settings
from services.cli import app as cli_app

ROOT = Path(__file__).resolve().parent.parent
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
SERVICES = COMPOSE["services"]
SETTINGS_ENV = {f"CTX_{name.upper()}" for name in Settings.model_fields}


try:  # typer 0.29 vendors its own click
    from typer._click.exceptions import UsageError
except ImportError:  # pragma: no cover - a typer on the real click
    from click.exceptions import UsageError


def parse_ctx(argv: list[str]) -> tuple[list[str], object]:
    """Resolve ``ctx ARGS`` to its click command and parse its options (nothing runs): the
    subcommand path and the parsed context."""
    assert argv[0] == "ctx", argv
    cmd = typer.main.get_command(cli_app)
    args, path = argv[1:], []
    while hasattr(cmd, "resolve_command"):  # a group
        name, cmd, args = cmd.resolve_command(cmd.context_class(cmd), args)
        assert cmd is not None, f"ctx has no command {name!r}"
        path.append(name)
    return path, cmd.make_context(" ".join(["ctx", *path]), list(args))


def command_of(service: str) -> list[str]:
    cmd = SERVICES[service]["command"]
    if cmd[:2] == ["sh", "-c"]:  # $$ is compose's escape for a literal $; expand defaults
        text = cmd[2].replace("$$", "$")
        text = re.sub(r"\$\{\w+:-([^}]*)\}", r"\1", text)
        text = re.sub(r"\$\(hostname\)", "host", text)
        cmd = shlex.split(text)
        if cmd[0] == "exec":
            cmd = cmd[1:]
    return cmd


def env_of(service: str) -> dict[str, str]:
    env = SERVICES[service].get("environment") or {}
    assert isinstance(env, dict), f"{service}: environment as a mapping"
    return {k: str(v) for k, v in env.items()}


def test_the_services_the_readme_promises() -> None:
    readme = (ROOT / "README.md").read_text()
    assert "docker compose up -d --scale worker=4" in readme
    assert set(SERVICES) == {"postgres", "redis", "migrate", "api", "worker", "flower"}
    assert SERVICES["postgres"]["image"].startswith("postgres:")
    assert SERVICES["redis"]["image"].startswith("redis:")
    for name in ("migrate", "api", "worker"):
        assert SERVICES[name]["build"] == "."
    # "the API on 127.0.0.1:8000 ... Flower on 127.0.0.1:5555": published on loopback only
    assert SERVICES["api"]["ports"] == ["127.0.0.1:8000:8000"]
    assert SERVICES["flower"]["ports"] == ["127.0.0.1:5555:5555"]
    assert "127.0.0.1:8000" in readme and "127.0.0.1:5555" in readme
    for name in ("postgres", "redis", "migrate", "worker"):
        assert "ports" not in SERVICES[name], f"{name} must not be published"
    # a worker scales: no fixed name, port or container_name
    assert "container_name" not in SERVICES["worker"]


def test_commands_exist_in_the_ctx_cli() -> None:
    assert parse_ctx(command_of("migrate"))[0] == ["db", "upgrade"]
    path, serve = parse_ctx(command_of("api"))
    assert path == ["serve"]
    assert (serve.params["host"], serve.params["port"]) == ("0.0.0.0", 8000)
    path, worker = parse_ctx(command_of("worker"))
    assert path == ["worker"]
    assert worker.params["concurrency"] == 2 and worker.params["name"] == "worker-host@%h"
    # the Dockerfile's default command is the API's
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert 'CMD ["ctx", "serve", "--host", "0.0.0.0", "--port", "8000"]' in dockerfile
    # the worker's health check names the real Celery app
    health = " ".join(SERVICES["worker"]["healthcheck"]["test"])
    assert "celery -A services.worker.celery_app inspect ping" in health
    import services.worker.celery_app as celery_app

    assert celery_app.app.main == "ctx"
    api_health = " ".join(SERVICES["api"]["healthcheck"]["test"])
    assert "http://127.0.0.1:8000/healthz" in api_health


@pytest.mark.parametrize("service", ["migrate", "api", "worker"])
def test_env_names_are_settings(service: str) -> None:
    env = env_of(service)
    ctx_vars = {k for k in env if k.startswith("CTX_")}
    assert ctx_vars and ctx_vars <= SETTINGS_ENV, ctx_vars - SETTINGS_ENV
    for k in ctx_vars:  # each value validates (a ${VAR:-} default is empty)
        value = re.sub(r"\$\{\w+:-([^}]*)\}", r"\1", env[k])
        if value:
            Settings.model_validate({k.removeprefix("CTX_").lower(): value})


def test_hosts_and_start_order() -> None:
    db_env = env_of("api")
    pg = SERVICES["postgres"]["environment"]
    assert db_env["CTX_DATABASE_URL"] == (f"postgresql+psycopg://{pg['POSTGRES_USER']}:"
                                          f"{pg['POSTGRES_PASSWORD']}@postgres:5432/"
                                          f"{pg['POSTGRES_DB']}")
    assert env_of("migrate")["CTX_DATABASE_URL"] == db_env["CTX_DATABASE_URL"]
    for service in ("api", "worker"):
        env = env_of(service)
        assert env["CTX_BROKER_URL"].startswith("redis://redis:6379/")
        assert env["CTX_RESULT_BACKEND"].startswith("redis://redis:6379/")
    # API and workers on the same broker and result backend; workers stateless (no database)
    assert env_of("worker")["CTX_BROKER_URL"] == db_env["CTX_BROKER_URL"]
    assert env_of("worker")["CTX_RESULT_BACKEND"] == db_env["CTX_RESULT_BACKEND"]
    assert "CTX_DATABASE_URL" not in env_of("worker")
    # the allowlist reaches both the API and the workers (the workers re-check it)
    assert "CTX_OBJECTIVE_MODULES" in env_of("api") and "CTX_OBJECTIVE_MODULES" in env_of("worker")
    flower = SERVICES["flower"]["environment"]
    assert flower["CELERY_BROKER_URL"] == db_env["CTX_BROKER_URL"]
    assert SERVICES["flower"]["command"][:2] == ["celery", "flower"]
    # start order: database healthy -> migrate -> api; workers and flower after redis
    dep = {name: s.get("depends_on", {}) for name, s in SERVICES.items()}
    assert dep["migrate"] == {"postgres": {"condition": "service_healthy"}}
    assert dep["api"] == {"migrate": {"condition": "service_completed_successfully"},
                          "redis": {"condition": "service_healthy"}}
    assert dep["worker"] == {"redis": {"condition": "service_healthy"}}
    assert dep["flower"] == {"redis": {"condition": "service_healthy"}}
    for name in ("postgres", "redis"):
        assert SERVICES[name]["healthcheck"]["test"], name
    assert SERVICES["migrate"]["restart"] == "no"
    assert set(COMPOSE["volumes"]) == {"pgdata", "redisdata"}


def test_parse_ctx_refuses_what_the_cli_refuses() -> None:
    """The check has teeth: a missing command or an unknown option is an error."""
    with pytest.raises(UsageError, match="No such command 'servee'"):
        parse_ctx(["ctx", "servee"])
    with pytest.raises(UsageError):
        parse_ctx(["ctx", "serve", "--hots", "0.0.0.0"])
    with pytest.raises(UsageError):
        parse_ctx(["ctx", "worker", "-c", "two"])
