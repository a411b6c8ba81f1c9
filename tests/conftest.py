"""Shared fixtures: repo paths, unique telemetry names."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
CONFIGS = REPO / "configs"


@pytest.fixture
def repo() -> Path:
    return REPO


@pytest.fixture
def telemetry_name() -> str:
    """A unique ring/mailbox name so parallel runs never collide."""
    return f"t{os.getpid()}_{uuid.uuid4().hex[:8]}"


@pytest.fixture(autouse=True, scope="session")
def _reap_rings_at_the_end() -> Iterator[None]:
    """Every ring this session's tests (and their child processes) left in /dev/shm is
    unlinked at the end: killed loops and failed tests leave theirs, and unique names are
    never claimed again (framework.telemetry.reap_dead_rings)."""
    yield
    from framework.telemetry import reap_dead_rings

    base = Path("/tmp") / f"pc-{os.getpid()}"
    if base.is_dir():
        saved = os.environ.get("PROSTHESIS_RUNTIME_DIR")
        os.environ["PROSTHESIS_RUNTIME_DIR"] = str(base)
        try:
            reap_dead_rings(include_own=True)
        finally:
            if saved is None:
                os.environ.pop("PROSTHESIS_RUNTIME_DIR", None)
            else:
                os.environ["PROSTHESIS_RUNTIME_DIR"] = saved


@pytest.fixture(autouse=True)
def _runtime_dir(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    # Unix socket paths must stay short: use a short private dir per session.
    base = Path("/tmp") / f"pc-{os.getpid()}"
    base.mkdir(exist_ok=True, mode=0o700)
    base.chmod(0o700)  # the loop refuses a runtime directory others may enter
    monkeypatch.setenv("PROSTHESIS_RUNTIME_DIR", str(base))
