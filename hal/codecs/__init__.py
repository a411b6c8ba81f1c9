"""Pure bytes <-> frame functions, one module per wire format.

Nothing here does I/O or keeps time: every function is deterministic and is
tested with golden vectors (``tests/hal/test_codecs_*.py``).
"""

class CodecError(ValueError):
    """Bytes that do not form a valid frame (names the format and the reason)."""
