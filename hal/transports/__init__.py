"""Transports: CAN (python-can), serial (pyserial, pseudo-terminals), UDP.

A transport moves bytes or CAN frames and knows nothing about their meaning;
receiver threads hand decoded samples to single-slot mailboxes so the loop
never blocks on I/O.
"""

from hal.errors import HalError


class TransportError(HalError, OSError):
    """A transport cannot be opened or has failed (names the interface and channel).

    Also an ``OSError``: callers that handle I/O failures generically still catch it."""
