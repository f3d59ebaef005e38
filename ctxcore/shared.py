"""Payloads shared with workers by key, so that a batch carries a key and not state.

Some objectives need more than a few params: the Table II runs of ``ctx evaluate`` need the
study's policy and its final surrogate (hundreds of kB). The caller hands such a payload to its
executor once (:meth:`ctxcore.executors.Executor.share`), which returns a content key and puts the
payload where its workers can read it (this process, a directory the pool's processes read, the
Celery result backend); the objective's params then carry only the key, and a worker loads the
payload once per process with :func:`load`.

How a worker finds a payload is registered with :func:`add_loader` by the side that starts the
worker (ctxcore's process pool, the Celery worker), so this module imports no queue code.
"""

from __future__ import annotations

import hashlib
import json
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ctxcore.errors import ObjectiveError

Loader = Callable[[str], "str | bytes | None"]

_LOCK = threading.Lock()
_PAYLOADS: dict[str, Any] = {}
_LOADERS: list[Loader] = []


def encode(payload: Any) -> tuple[str, str]:
    """``(key, text)``: the canonical JSON of ``payload`` and the first 20 hex digits of its
    SHA-256 (two equal payloads share one key whatever their dict order)."""
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:20], text


def put(payload: Any) -> str:
    """Keep ``payload`` in this process under its key; returns the key."""
    key, text = encode(payload)
    with _LOCK:
        _PAYLOADS.setdefault(key, json.loads(text))
    return key


def add_loader(loader: Loader) -> None:
    """Register ``loader(key) -> JSON text | None``, asked (in order) for keys not held here."""
    with _LOCK:
        if loader not in _LOADERS:
            _LOADERS.append(loader)


def load(key: str) -> Any:
    """The payload of ``key``: held here, else from the first loader that has it (then kept).

    Raises :class:`ObjectiveError` when no loader has it (e.g. it expired from the result
    backend), naming the key.
    """
    with _LOCK:
        if key in _PAYLOADS:
            return _PAYLOADS[key]
        loaders = list(_LOADERS)
    for loader in loaders:
        text = loader(key)
        if text is None:
            continue
        payload = json.loads(text)
        if encode(payload)[0] != key:
            raise ObjectiveError(f"shared payload {key}: its content does not match its key")
        with _LOCK:
            _PAYLOADS[key] = payload
        return payload
    raise ObjectiveError(f"shared payload {key} not found in this worker (looked in "
                         f"{len(loaders)} places); the client shares it before its first batch, "
                         "so it expired or the worker reads another store")


class DirectoryStore:
    """Payloads as ``DIR/KEY.json`` files: how ctxcore's local pool shares them with its
    processes (written by the parent before it submits a batch that needs them)."""

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)

    def write(self, payload: Any) -> str:
        key, text = encode(payload)
        path = self.directory / f"{key}.json"
        if not path.exists():
            tmp = path.with_suffix(".tmp")
            tmp.write_text(text)
            tmp.replace(path)  # atomic: a reader never sees half a file
        return key

    def __call__(self, key: str) -> str | None:
        path = self.directory / f"{key}.json"
        return path.read_text() if path.exists() else None

    def __eq__(self, other: object) -> bool:
        return isinstance(other, DirectoryStore) and other.directory == self.directory

    def __hash__(self) -> int:
        return hash(self.directory)
