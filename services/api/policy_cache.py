"""In-memory numpy policies per study for ``/policy``: never a fit on the request path.

The latest policy of a study is cached; the orchestrator of this process pushes each new version
(:meth:`PolicyCache.publish`), and a cheap version read from the database at most every ``ttl``
seconds picks up versions published by other processes. Pinned versions sit in a small LRU.

Stale-while-revalidate: once a study's entry is cached, a request never waits on the database.
When the entry is older than ``ttl`` the request is answered from it and one background thread
per study re-reads the version; so a stalled or unreachable database leaves ``/policy``
answering the last version it saw (a newer version shows up one refresh after ``ttl``). Only a
study's first request (nothing cached yet) reads the database on the request's thread:
:meth:`PolicyCache.cached` tells an ``async`` handler whether it may answer on the event loop.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass

from ctxcore.policy import Policy
from services.api.errors import Conflict, NotFound
from services.api.store import Store

log = logging.getLogger("ctx.api.policy")


@dataclass
class _Latest:
    version: int
    policy: Policy | None
    checked: float


class PolicyCache:
    """Thread-safe cache of :class:`ctxcore.Policy` objects (see the module docstring)."""

    def __init__(self, store: Store, ttl: float = 1.0, pinned_size: int = 64) -> None:
        self.store = store
        self.ttl = ttl
        self._latest: dict[str, _Latest] = {}
        self._pinned: OrderedDict[tuple[str, int], Policy] = OrderedDict()
        self._pinned_size = pinned_size
        self._lock = threading.Lock()
        self._refreshing: set[str] = set()  # studies with a background refresh in flight

    def publish(self, study_id: str, policy: Policy) -> None:
        """A new version from this process's orchestrator."""
        with self._lock:
            cur = self._latest.get(study_id)
            if cur is None or cur.version <= policy.version:
                self._latest[study_id] = _Latest(policy.version, policy, time.monotonic())

    def get(self, study_id: str, version: int | None = None) -> Policy:
        """The latest policy (or ``version``); :class:`NotFound` / :class:`Conflict` if none."""
        if version is not None:
            return self._get_pinned(study_id, version)
        entry = self._latest.get(study_id)
        now = time.monotonic()
        if entry is None:  # nothing to serve yet: read it now
            entry = self._refresh(study_id, entry, now)
        elif now - entry.checked >= self.ttl:
            self._revalidate(study_id)
        if entry.policy is None:
            raise Conflict(f"study {study_id} has no policy yet (its first outer iteration "
                           "has not finished)")
        return entry.policy

    def cached(self, study_id: str, version: int | None = None) -> bool:
        """Whether :meth:`get` answers from memory (no database read on the caller's thread)."""
        if version is None:
            return study_id in self._latest
        entry = self._latest.get(study_id)
        return (entry is not None and entry.version == version) or \
            (study_id, version) in self._pinned

    def _revalidate(self, study_id: str) -> None:
        """Re-read the study's version in a background thread (one at a time per study)."""
        with self._lock:
            if study_id in self._refreshing:
                return
            self._refreshing.add(study_id)
        threading.Thread(target=self._background_refresh, args=(study_id,), daemon=True,
                         name=f"ctx-policy-refresh-{study_id[:8]}").start()

    def _background_refresh(self, study_id: str) -> None:
        try:
            self._refresh(study_id, self._latest.get(study_id), time.monotonic())
        except NotFound:
            pass  # the study is gone; _refresh dropped its entry
        except Exception:  # noqa: BLE001 - the database failed: keep serving, retry after ttl
            log.warning("policy refresh of study %s failed; serving the cached version",
                        study_id, exc_info=True)
            entry = self._latest.get(study_id)
            if entry is not None:
                entry.checked = time.monotonic()
        finally:
            with self._lock:
                self._refreshing.discard(study_id)

    def _refresh(self, study_id: str, entry: _Latest | None, now: float) -> _Latest:
        version = self.store.policy_version(study_id)
        if version is None:
            with self._lock:
                self._latest.pop(study_id, None)
            raise NotFound(f"no study {study_id}")
        if entry is not None and entry.version >= version:
            entry.checked = now
            return entry
        policy = None
        if version > 0:
            row = self.store.policy(study_id)
            policy = Policy(row.artifact) if row is not None else None
        fresh = _Latest(policy.version if policy else 0, policy, now)
        with self._lock:
            cur = self._latest.get(study_id)
            if cur is not None and cur.version > fresh.version:
                cur.checked = now
                return cur
            self._latest[study_id] = fresh
        return fresh

    def _get_pinned(self, study_id: str, version: int) -> Policy:
        entry = self._latest.get(study_id)
        if entry is not None and entry.policy is not None and entry.version == version:
            return entry.policy
        key = (study_id, version)
        with self._lock:
            if key in self._pinned:
                self._pinned.move_to_end(key)
                return self._pinned[key]
        row = self.store.policy(study_id, version)
        if row is None:
            if self.store.policy_version(study_id) is None:
                raise NotFound(f"no study {study_id}")
            raise NotFound(f"study {study_id} has no policy version {version}")
        policy = Policy(row.artifact)
        with self._lock:
            self._pinned[key] = policy
            while len(self._pinned) > self._pinned_size:
                self._pinned.popitem(last=False)
        return policy
