"""Plugin registry over ``importlib.metadata`` entry points.

One mechanism for everything pluggable. Groups: ``prosthesis.controllers``,
``prosthesis.devices``, ``prosthesis.hal_modes`` (``hal.mode``),
``prosthesis.sim_humans`` (``sim.human.type``) and ``prosthesis.qp_backends``
(the ID-CLF-QP's ``qp.backend``). Built-ins are
registered in this project's own ``pyproject.toml``, so a third-party package
registers the same way. Imports are lazy: a plugin module is imported only when
its name is loaded. Tests (and embedding applications) may ``inject`` a class.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from importlib import metadata
from typing import Any

CONTROLLERS = "prosthesis.controllers"
DEVICES = "prosthesis.devices"
HAL_MODES = "prosthesis.hal_modes"
SIM_HUMANS = "prosthesis.sim_humans"
QP_BACKENDS = "prosthesis.qp_backends"
GROUPS = (CONTROLLERS, DEVICES, HAL_MODES, SIM_HUMANS, QP_BACKENDS)


class PluginError(Exception):
    """A plugin cannot be found, is registered twice, or fails to import."""


class UnknownPluginError(PluginError):
    pass


class DuplicatePluginError(PluginError):
    pass


class PluginImportError(PluginError):
    pass


@dataclass(frozen=True, slots=True)
class PluginInfo:
    group: str
    name: str
    target: str
    distribution: str


class Registry:
    def __init__(self) -> None:
        self._infos: dict[str, dict[str, PluginInfo]] = {g: {} for g in GROUPS}
        self._loaded: dict[tuple[str, str], Any] = {}
        self._duplicates: dict[tuple[str, str], list[PluginInfo]] = {}
        self._scanned = False

    def scan(self) -> None:
        """Read entry points (no plugin module is imported here)."""
        for group in GROUPS:
            for ep in metadata.entry_points(group=group):
                dist = ep.dist.name if ep.dist is not None else "<unknown distribution>"
                self._add(PluginInfo(group, ep.name, ep.value, dist))
        self._scanned = True

    def _add(self, info: PluginInfo) -> None:
        existing = self._infos[info.group].get(info.name)
        if existing is not None and (existing.target, existing.distribution) != (info.target, info.distribution):
            self._duplicates.setdefault((info.group, info.name), [existing]).append(info)
            return
        self._infos[info.group][info.name] = info

    def inject(self, group: str, name: str, obj: Any, distribution: str = "<injected>") -> None:
        """Register an already imported class (tests, embedding)."""
        self._ensure()
        target = f"{getattr(obj, '__module__', '?')}:{getattr(obj, '__qualname__', name)}"
        self._add(PluginInfo(group, name, target, distribution))
        if (group, name) not in self._duplicates:
            self._loaded[(group, name)] = obj

    def _ensure(self) -> None:
        if not self._scanned:
            self.scan()

    def names(self, group: str) -> list[str]:
        self._ensure()
        return sorted(self._infos[group])

    def infos(self, group: str) -> list[PluginInfo]:
        self._ensure()
        return [self._infos[group][n] for n in sorted(self._infos[group])]

    def load(self, group: str, name: str) -> Any:
        """Import (once) and return the plugin class registered as ``name``."""
        self._ensure()
        if group not in self._infos:
            raise UnknownPluginError(f"unknown plugin group '{group}'")
        dups = self._duplicates.get((group, name))
        if dups:
            where = " and ".join(f"{d.distribution} ({d.target})" for d in dups)
            raise DuplicatePluginError(f"plugin name '{name}' in {group} is registered twice: by {where}")
        key = (group, name)
        if key in self._loaded:
            return self._loaded[key]
        info = self._infos[group].get(name)
        if info is None:
            known = ", ".join(self.names(group)) or "none"
            raise UnknownPluginError(f"no plugin named '{name}' in {group} (known: {known})")
        module_name, _, attr = info.target.partition(":")
        try:
            module = importlib.import_module(module_name)
            obj: Any = module
            for part in attr.split(".") if attr else []:
                obj = getattr(obj, part)
        except Exception as exc:
            raise PluginImportError(
                f"plugin '{name}' ({info.target}, from {info.distribution}) failed to import: "
                f"{type(exc).__name__}: {exc}") from exc
        self._loaded[key] = obj
        return obj


_DEFAULT: Registry | None = None


def default_registry() -> Registry:
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = Registry()
    return _DEFAULT
