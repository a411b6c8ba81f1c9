"""Users, roles, bearer tokens, password login and browser sessions.

Only hashes are kept: the SHA-256 of each bearer token (from ``dashboard.users``
or the environment) and argon2 hashes of passwords. Token hashes are compared
with :func:`hmac.compare_digest` against every user, so the time taken does not
say which user (or how much of a hash) matched.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError, VerifyMismatchError

from framework.config.dashboard import DashboardConfig

log = logging.getLogger(__name__)

Role = Literal["viewer", "operator"]
ROLE_RANK: dict[str, int] = {"viewer": 0, "operator": 1}
ENV_TOKENS: dict[str, Role] = {"PROSTHESIS_OPERATOR_TOKEN": "operator",
                               "PROSTHESIS_VIEWER_TOKEN": "viewer"}
SESSION_COOKIE = "pc_session"
#: A fixed argon2 hash verified when the user name is unknown, so a login for
#: a missing user costs the same time as one with a wrong password.
_DUMMY_HASH = PasswordHasher().hash("not-a-real-password")


@dataclass(frozen=True, slots=True)
class Principal:
    """Who made a request."""

    name: str
    role: Role

    @property
    def who(self) -> str:
        """Name sent with commands (the loop records it as ``operator:<who>``)."""
        return self.name[:24]

    def may(self, role: Role) -> bool:
        return ROLE_RANK[self.role] >= ROLE_RANK[role]


@dataclass(frozen=True, slots=True)
class _TokenEntry:
    digest: bytes
    principal: Principal


def sha256_hex(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


class Authenticator:
    """Resolves a bearer token, a password or a session id to a :class:`Principal`."""

    def __init__(self, config: DashboardConfig, environ: dict[str, str] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        env = os.environ if environ is None else environ
        self._clock = clock
        self._tokens: list[_TokenEntry] = []
        self._passwords: dict[str, tuple[str, Principal]] = {}
        for user in config.users:
            principal = Principal(user.name, user.role)
            if user.token_sha256:
                self._tokens.append(_TokenEntry(bytes.fromhex(user.token_sha256), principal))
            if user.password_hash:
                self._passwords[user.name] = (user.password_hash, principal)
        for var, role in ENV_TOKENS.items():
            token = env.get(var)
            if token:
                self._tokens.append(_TokenEntry(hashlib.sha256(token.encode()).digest(),
                                                Principal(role, role)))
        if not self._tokens and not self._passwords:
            log.warning("dashboard has no users: every request will be refused (401)")
        self._hasher = PasswordHasher()
        self._ttl_s = config.session_ttl_s
        self._max_sessions = config.max_sessions
        #: sha256(sid) -> (principal, expiry); insertion order = age, so the oldest is first.
        self._sessions: dict[str, tuple[Principal, float]] = {}
        self._next_sweep = 0.0
        self._lock = threading.Lock()
        self.logins = LoginLimiter(config.login_failures_per_minute, config.login_concurrency, clock)

    @property
    def user_count(self) -> int:
        return len(self._tokens) + len(self._passwords)

    def from_token(self, token: str) -> Principal | None:
        digest = hashlib.sha256(token.encode()).digest()
        found: Principal | None = None
        for entry in self._tokens:  # no early exit: same work whichever entry matches
            if hmac.compare_digest(entry.digest, digest):
                found = entry.principal
        return found

    def from_password(self, name: str, password: str) -> Principal | None:
        stored = self._passwords.get(name)
        try:
            self._hasher.verify(stored[0] if stored else _DUMMY_HASH, password)
        except (VerifyMismatchError, VerificationError, InvalidHashError):
            return None
        return stored[1] if stored else None

    @property
    def session_count(self) -> int:
        with self._lock:
            return len(self._sessions)

    def _sweep(self, now: float) -> None:
        """Drop expired sessions (caller holds the lock). Runs on access, at most every
        tenth of the lifetime, so the dict never holds more than it did in one lifetime."""
        if now < self._next_sweep:
            return
        self._next_sweep = now + self._ttl_s / 10
        for key in [k for k, (_, expiry) in self._sessions.items() if expiry <= now]:
            del self._sessions[key]

    def open_session(self, principal: Principal) -> str:
        sid = secrets.token_urlsafe(32)
        with self._lock:
            now = self._clock()
            self._sweep(now)
            while len(self._sessions) >= self._max_sessions:  # oldest first (insertion order)
                del self._sessions[next(iter(self._sessions))]
            self._sessions[sha256_hex(sid)] = (principal, now + self._ttl_s)
        return sid

    def from_session(self, sid: str) -> Principal | None:
        key = sha256_hex(sid)  # keyed by hash, so dict lookup timing reveals nothing of sid
        with self._lock:
            now = self._clock()
            self._sweep(now)
            entry = self._sessions.get(key)
            if entry is None:
                return None
            if entry[1] <= now:
                del self._sessions[key]
                return None
            return entry[0]

    def close_session(self, sid: str) -> None:
        with self._lock:
            self._sessions.pop(sha256_hex(sid), None)


class LoginLimiter:
    """Failed-login counts per client address and per user name over a sliding minute,
    and a bound on password checks in flight (argon2 costs ~0.2 s of a core each)."""

    WINDOW_S = 60.0
    MAX_KEYS = 10_000  # addresses + names tracked; the stalest go first

    def __init__(self, failures: int, concurrency: int,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.failures = failures
        self._clock = clock
        self._fails: dict[str, deque[float]] = {}
        self._lock = threading.Lock()
        self.checks = threading.BoundedSemaphore(concurrency)

    @staticmethod
    def keys(address: str, name: str | None) -> list[str]:
        return [f"addr:{address}"] + ([f"user:{name}"] if name else [])

    def _recent(self, key: str, now: float) -> deque[float] | None:
        times = self._fails.get(key)
        if times is None:
            return None
        while times and times[0] <= now - self.WINDOW_S:
            times.popleft()
        if not times:
            del self._fails[key]
            return None
        return times

    def retry_after(self, address: str, name: str | None) -> float:
        """Seconds until this address and name may try again (0 = now)."""
        with self._lock:
            now = self._clock()
            wait = 0.0
            for key in self.keys(address, name):
                times = self._recent(key, now)
                if times is not None and len(times) >= self.failures:
                    wait = max(wait, times[-self.failures] + self.WINDOW_S - now)
            return wait

    def failed(self, address: str, name: str | None) -> None:
        with self._lock:
            now = self._clock()
            for key in self.keys(address, name):
                times = self._recent(key, now) or deque(maxlen=self.failures)
                times.append(now)
                self._fails.pop(key, None)
                self._fails[key] = times  # re-inserted: dict order = staleness
            while len(self._fails) > self.MAX_KEYS:
                del self._fails[next(iter(self._fails))]

    def succeeded(self, name: str | None) -> None:
        # Only the name's count: a valid account must not reset its address's failures.
        if name:
            with self._lock:
                self._fails.pop(f"user:{name}", None)

    @property
    def tracked(self) -> int:
        with self._lock:
            return len(self._fails)


def hash_password(password: str) -> str:
    """argon2 hash for ``dashboard.users[].password_hash``."""
    return PasswordHasher().hash(password)
