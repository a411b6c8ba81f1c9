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

    def __init__(self, config: DashboardConfig, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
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
        self._sessions: dict[str, tuple[Principal, float]] = {}
        self._lock = threading.Lock()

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

    def open_session(self, principal: Principal) -> str:
        sid = secrets.token_urlsafe(32)
        with self._lock:
            self._sessions[sha256_hex(sid)] = (principal, time.monotonic() + self._ttl_s)
        return sid

    def from_session(self, sid: str) -> Principal | None:
        key = sha256_hex(sid)  # keyed by hash, so dict lookup timing reveals nothing of sid
        with self._lock:
            entry = self._sessions.get(key)
            if entry is None:
                return None
            if entry[1] < time.monotonic():
                del self._sessions[key]
                return None
            return entry[0]

    def close_session(self, sid: str) -> None:
        with self._lock:
            self._sessions.pop(sha256_hex(sid), None)


def hash_password(password: str) -> str:
    """argon2 hash for ``dashboard.users[].password_hash``."""
    return PasswordHasher().hash(password)
