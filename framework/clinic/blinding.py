"""Blinding a trial's record: the compared slot's controller shows only as its code.

Applied to ``trial.json`` and the MCAP metadata by the recorder when the run config
carries ``trial.study_code``. The code -> controller allocation lives only in the study
directory's ``allocation.json``, read by ``prosthesis study unblind``.
"""

from __future__ import annotations

import copy
import re
from typing import Any

from framework.trial.model import TrialInfo

BLINDED_SLOT = "knee"
BLINDED_PREFIX = "blinded:"


def blinded_name(code: str) -> str:
    return f"{BLINDED_PREFIX}{code}"


def blind_ring(ring: dict[str, Any], code: str, slot: str = BLINDED_SLOT) -> dict[str, Any]:
    """The loop's ring metadata with the slot's controller table replaced by codes (the
    fallback keeps its name: it is not what is compared)."""
    out = copy.deepcopy(ring)
    table = out.get("controllers")
    if isinstance(table, dict) and isinstance(table.get(slot), list):
        names = table[slot]
        table[slot] = [blinded_name(code) if i == 0 else f"{BLINDED_PREFIX}other{i}"
                       for i in range(len(names))]
    return out


def blind_config(config: dict[str, Any], code: str, slot: str = BLINDED_SLOT) -> dict[str, Any]:
    """The config (as data) with the slot's controller, params, fallback and alternatives
    replaced: the fallback may be one of the compared controllers."""
    out = copy.deepcopy(config)
    controllers = out.get("controllers", {})
    slots = controllers.get("slots", controllers) if isinstance(controllers, dict) else {}
    target = slots.get(slot) if isinstance(slots, dict) else None
    if isinstance(target, dict):
        target["type"] = blinded_name(code)
        target["params"] = {}
        target["alternatives"] = []
        if isinstance(target.get("fallback"), dict):
            target["fallback"] = {"type": f"{BLINDED_PREFIX}fallback", "params": {}}
    return out


def blind_info(info: TrialInfo, code: str, slot: str = BLINDED_SLOT) -> TrialInfo:
    """A copy of ``info`` that names the slot's controller only by ``code``."""
    out = info.model_copy(deep=True)
    if slot in out.controllers:
        out.controllers[slot] = code
    out.alternatives.pop(slot, None)
    out.config = blind_config(out.config, code, slot)
    out.ring = blind_ring(out.ring, code, slot)
    return out


def secret_names(config: Any, slot: str = BLINDED_SLOT) -> list[str]:
    """Controller names of the slot that a blinded record must not show (longest first, so
    ``id_clf_qp_no_sensor`` is replaced before its prefix ``id_clf_qp``)."""
    spec = config.controllers.slots.get(slot)
    if spec is None:
        return []
    names = {spec.type, *(a.type for a in spec.alternatives)}
    if spec.fallback is not None:
        names.add(spec.fallback.type)
    return sorted(names, key=len, reverse=True)


def blind_text(text: str, names: list[str], code: str) -> str:
    """Whole names only: ``pd`` inside ``ankle_setpoint_pd`` stays."""
    for name in names:
        text = re.sub(rf"(?<![A-Za-z0-9_:]){re.escape(name)}(?![A-Za-z0-9_])",
                      blinded_name(code), text)
    return text


def blind_event(event: dict[str, Any], names: list[str], code: str) -> dict[str, Any]:
    if not names:
        return event
    out = dict(event)
    for key in ("detail", "kind"):
        if isinstance(out.get(key), str):
            out[key] = blind_text(out[key], names, code)
    return out
