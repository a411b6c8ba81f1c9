"""Alembic environment: runs on the connection :func:`framework.clinic.db.migrate` passes."""

from alembic import context
from sqlalchemy import Connection, create_engine

from framework.clinic.db import Base

config = context.config
connection = config.attributes.get("connection")


def _run(conn: Connection) -> None:
    # batch mode: SQLite alters tables by copying them
    context.configure(connection=conn, target_metadata=Base.metadata, render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()


if connection is not None:
    _run(connection)
else:  # the alembic command line: sqlalchemy.url from alembic.ini
    engine = create_engine(str(config.get_main_option("sqlalchemy.url")))
    with engine.begin() as conn:
        _run(conn)
