"""The hardware abstraction layer: one factory for every mode.

``hal.open(config, services)`` resolves ``hal.mode`` through the
``prosthesis.hal_modes`` entry points (built-ins: ``sim``, ``emulated``,
``hardware``, ``standin``; a lab adds its own the same way) and returns the
run's :class:`~hal.interfaces.HardwareLayer` (devices only). A mode that runs
something beside the devices (the simulated world, the emulator process) adds
it to ``services`` (:class:`framework.services.ServiceSet`), which the loop
steps once per tick.

A mode opener is a callable ``(config: RunConfig, services: ServiceSet) ->
HardwareLayer``; it raises :class:`~hal.errors.HalError` subclasses only.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

from hal.errors import DeviceOpenError, HalConfigError, HalError, HalModeError

if TYPE_CHECKING:
    from framework.config.models import RunConfig
    from framework.registry import Registry
    from framework.services import ServiceSet
    from hal.interfaces import HardwareLayer

__all__ = ["DeviceOpenError", "HalConfigError", "HalError", "HalModeError", "ModeOpener", "open"]


class ModeOpener(Protocol):
    def __call__(self, config: RunConfig, services: ServiceSet) -> HardwareLayer: ...


def open(config: RunConfig, services: ServiceSet | None = None,
         registry: Registry | None = None) -> HardwareLayer:
    """The device set of ``config.hal.mode``; imports only that mode's modules."""
    from framework.registry import HAL_MODES, PluginError, default_registry
    from framework.services import ServiceSet

    registry = registry or default_registry()
    mode = config.hal.mode
    try:
        opener: ModeOpener = registry.load(HAL_MODES, mode)
    except PluginError as exc:
        raise HalModeError(f"hal.mode '{mode}': {exc}") from exc
    return opener(config, services if services is not None else ServiceSet())
