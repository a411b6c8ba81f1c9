"""Errors of the clinic package (importable without the database drivers)."""


class DatabaseError(Exception):
    """The database cannot be opened, or a request names something that is not there."""
