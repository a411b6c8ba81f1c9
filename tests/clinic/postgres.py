"""A real PostgreSQL server for the tests: Debian's binaries, a cluster made with initdb
in a temporary directory, listening on a Unix socket only (no TCP port at all).

PostgreSQL refuses to run as root, and CI runs as root: then the server runs as
``nobody`` (``runuser``), in a directory under /tmp that ``nobody`` owns.
If the server cannot start, the fixture fails the test: it never skips.
"""

from __future__ import annotations

import glob
import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

SERVER_USER = "nobody"


def pg_bindir() -> Path:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/pg_ctl"))
    if not found:
        raise RuntimeError("PostgreSQL is not installed (Debian package postgresql; "
                           "`make test` installs it): no /usr/lib/postgresql/*/bin/pg_ctl")
    return Path(found[-1]).parent


def _as_server_user(argv: list[str]) -> list[str]:
    if os.geteuid() != 0:
        return argv
    runuser = shutil.which("runuser")
    if runuser is None:
        raise RuntimeError("running as root and no runuser to start PostgreSQL as another user")
    return [runuser, "-u", SERVER_USER, "--", *argv]


def _run(argv: list[str], what: str) -> None:
    result = subprocess.run(_as_server_user(argv), capture_output=True, text=True, timeout=120,
                            cwd="/")
    if result.returncode != 0:
        raise RuntimeError(f"{what} failed ({result.returncode}): {result.stderr or result.stdout}")


@contextmanager
def postgres_server() -> Iterator[str]:
    """Yields a SQLAlchemy URL of a fresh database ``clinic`` on a private server."""
    bindir = pg_bindir()
    # not pytest's tmp_path: its parents are root-only (0700) and the server user must enter
    root = Path(tempfile.mkdtemp(prefix="clinic-pg-", dir="/tmp"))
    if os.geteuid() == 0:
        import pwd

        entry = pwd.getpwnam(SERVER_USER)
        os.chown(root, entry.pw_uid, entry.pw_gid)
    data, log = root / "data", root / "server.log"
    started = False
    try:
        _run([str(bindir / "initdb"), "-D", str(data), "-A", "trust", "-U", "postgres",
              "-E", "UTF8", "--no-sync"], "initdb")
        _run([str(bindir / "pg_ctl"), "-D", str(data), "-l", str(log), "-w", "-t", "60",
              "-o", f"-k {root} -c listen_addresses='' -F", "start"], "pg_ctl start")
        started = True
        _run([str(bindir / "createdb"), "-h", str(root), "-U", "postgres", "clinic"], "createdb")
        yield f"postgresql+psycopg://postgres@/clinic?host={root}"
    finally:
        if started:
            subprocess.run(_as_server_user([str(bindir / "pg_ctl"), "-D", str(data), "-m", "fast",
                                            "-w", "stop"]), capture_output=True, timeout=60, cwd="/")
        shutil.rmtree(root, ignore_errors=True)
