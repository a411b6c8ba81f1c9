"""Fixtures for the clinic tests: trial databases on SQLite and on a real PostgreSQL."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import create_engine, text

from framework.clinic.db import TrialDatabase
from tests.clinic.postgres import postgres_server
from tests.trials.conftest import recorders  # noqa: F401 - shared fixture


@pytest.fixture(scope="session")
def postgres_url() -> Iterator[str]:
    with postgres_server() as url:
        yield url


def _fresh_pg_database(server_url: str) -> str:
    """A new empty database on the shared server (one per test: no state leaks)."""
    name = f"t_{uuid.uuid4().hex[:12]}"
    admin = create_engine(server_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    admin.dispose()
    return server_url.replace("/clinic?", f"/{name}?")


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'trials' / 'clinic.sqlite'}"
    return _fresh_pg_database(request.getfixturevalue("postgres_url"))


@pytest.fixture
def db(db_url: str) -> Iterator[TrialDatabase]:
    database = TrialDatabase(db_url)
    yield database
    database.close()
