"""One error hierarchy for everything the HAL reports at set-up and run time.

Every error names what is wrong and where (the mode, the device, the
transport's interface and channel). The CLI turns any :class:`HalError` into
one message and exit code 2, as it does for config errors.
"""

from __future__ import annotations


class HalError(Exception):
    """Base of every HAL failure."""


class HalConfigError(HalError, ValueError):
    """The ``hal`` section (or a device's ``params``) cannot be built: names the field and reason."""


class HalModeError(HalError):
    """``hal.mode`` names no registered mode, or the mode's modules cannot be imported."""


class DeviceOpenError(HalError):
    """A device could not be opened or configured at start (names the device and the cause)."""
