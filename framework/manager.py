"""Controller manager: loads the configured controllers, checks their joint
claims, runs them in order each tick with same-tick fallback, and applies
swaps atomically between ticks with a torque ramp.

Every candidate of a slot (its active type and its ``alternatives``) is built
and configured at load, off the loop, so a swap between ticks only activates.
A gain change builds a new instance in a worker thread (off the loop) and is
applied as a swap once ready.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import operator
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, ClassVar

from framework.config.base import PluginSpec
from framework.config.models import RunConfig
from framework.controller import ControlInputs, Controller, ControllerContext
from framework.controller import make_control_inputs as _make_inputs
from framework.limits import joint_limits
from framework.registry import CONTROLLERS, Registry
from framework.safety import SafetyEvent
from framework.signals import ControllerOutput, EstimatedState, QpStatus, SensorFrame

_NO_SLOTS: frozenset[str] = frozenset()
#: A controller whose ``activate`` raised is tried again this long after (seconds of the
#: loop's clock), the wait doubling with each failure up to the cap: a transient failure is
#: back within half a second (the fallback holds the joint meanwhile), and a failing build
#: that takes milliseconds costs them once every few seconds, not every tick (where it
#: would overrun the period for both joints). See docs/decisions/testing.md, session 23.
ACTIVATE_RETRY_S = 0.5
ACTIVATE_RETRY_MAX_S = 4.0
_CLOCK_EPS_S = 1e-9  # t = i * dt is not exact: a retry due at 0.5 s is due at tick 500 of 1 kHz
_RECORDED = frozenset({"active_name", "fallback_active"})  # the SlotRuntime fields the tick record shows
_UNSET = object()


class ControllerLoadError(Exception):
    pass


def build_controller(registry: Registry, spec: PluginSpec, slot: str, context: ControllerContext) -> Controller[Any]:
    cls = registry.load(CONTROLLERS, spec.type)
    if not (isinstance(cls, type) and issubclass(cls, Controller)):
        raise ControllerLoadError(f"plugin '{spec.type}' is not a Controller subclass")
    try:
        controller = cls.from_params(dict(spec.params), slot)
    except Exception as exc:  # a plugin's __init__ (or its Config) that raises: one message, not a traceback
        raise ControllerLoadError(f"controllers.{slot} ({spec.type}): cannot be built: "
                                  f"{type(exc).__name__}: {exc}") from exc
    try:
        controller.configure(context)
    except Exception as exc:  # a plugin's own check (gait, geometry): name the slot and plugin
        raise ControllerLoadError(f"controllers.{slot} ({spec.type}): cannot be configured: {exc}") from exc
    return controller


@dataclass
class Ramp:
    previous: Controller[Any]
    start_t: float
    duration_s: float


@dataclass
class SlotRuntime:
    name: str
    candidates: dict[str, Controller[Any]]
    names: list[str]
    active_name: str
    fallback: Controller[Any] | None
    fallback_active: bool = False
    fallback_reason: str = ""
    fallback_failed: bool = False  # the fallback failed too (events on the edge only)
    fallback_live: bool = False  # the fallback's activate() succeeded (and deactivate() is owed)
    ramp: Ramp | None = None
    pending: tuple[str, Controller[Any], str] | None = None  # a swap: (name, instance, who)
    #: a gain change built off the loop: (the controller name it is for, new instance, who)
    pending_params: tuple[str, Controller[Any], str] | None = None
    standing_by: bool = False  # another slot's controller commands this joint (activate on stepping in)
    #: how many times any slot's recorded state (``active_name``, ``fallback_active``) changed
    #: value: the loop rebuilds the record's slot states when this moved (one int compare a tick)
    changes: ClassVar[int] = 0

    def __setattr__(self, name: str, value: Any) -> None:
        # counted here, not at each assignment, so no writer of these two can be missed
        if name in _RECORDED and getattr(self, name, _UNSET) != value:
            SlotRuntime.changes += 1
        object.__setattr__(self, name, value)

    @property
    def active(self) -> Controller[Any]:
        return self.candidates[self.active_name]


@dataclass
class TickDecision:
    torques: dict[str, float]
    outputs: dict[str, ControllerOutput]
    fallback_slots: set[str] = field(default_factory=set)
    failed_slots: set[str] = field(default_factory=set)


def _finite(torque: dict[str, float], joints: tuple[str, ...]) -> bool:
    for joint in joints:  # noqa: SIM110 - all() over a generator costs a frame per joint
        if not math.isfinite(torque.get(joint, math.nan)):
            return False
    return True


_U8, _U32 = 255, 2**32 - 1
_QP_STATUSES = frozenset(int(status) for status in QpStatus)  # what readers decode (QpStatus(value))
#: QpStatus values are 0..n: a range compare on the fast path (an IntEnum's hash is Python code)
_QP_MAX = max(_QP_STATUSES) if set(range(len(_QP_STATUSES))) == _QP_STATUSES else -1


def _unrecordable(output: ControllerOutput) -> str:
    """Why the tick record cannot hold this output's own fields, or "" (the common case is
    type checks only, ~0.5 us). A plugin that returned, say, ``qp_iterations=2**70`` or a
    string CLF value passed the torque checks and then failed the publish stage every tick: 25
    ticks later the run stopped. Such an output is a failed update (the fallback takes over)."""
    o = output
    if (type(o.clf_v) is float and type(o.clf_vdot) is float and type(o.clf_bound) is float
            and type(o.delta) is float and type(o.solve_time_s) is float and 0 <= o.qp_status <= _QP_MAX
            and type(o.qp_iterations) is int and 0 <= o.qp_iterations <= _U32
            and type(o.contact_domain) is int and -1 <= o.contact_domain <= _U8):
        for value in o.desired_rad.values():
            if type(value) is not float:
                return _unrecordable_checked(o)
        for value in o.desired_vel_rad_s.values():
            if type(value) is not float:
                return _unrecordable_checked(o)
        return ""
    return _unrecordable_checked(o)


def _unrecordable_checked(output: ControllerOutput) -> str:
    """:func:`_unrecordable` off its fast path: every field converted as the record will."""
    for name in ("clf_v", "clf_vdot", "clf_bound", "delta", "solve_time_s"):
        value = getattr(output, name)
        try:
            float(value)
        except (TypeError, ValueError, OverflowError):
            return f"output field {name}={value!r:.40} is not a number"
    try:
        known = output.qp_status in _QP_STATUSES
    except TypeError:  # unhashable
        known = False
    if not known:
        return f"output field qp_status={output.qp_status!r:.40} is not a QpStatus"
    for name, low, high in (("qp_iterations", 0, _U32), ("contact_domain", -1, _U8)):
        value = getattr(output, name)
        try:
            number = operator.index(value)
        except TypeError:
            return f"output field {name}={value!r:.40} is not an integer"
        if not low <= number <= high:
            return f"output field {name}={number:.3g} is outside {low}..{high}"
    for values in (output.desired_rad, output.desired_vel_rad_s):
        for joint in ("knee", "ankle"):  # the record's joints; other keys are not recorded
            value = values.get(joint, 0.0)
            try:
                float(value)
            except (TypeError, ValueError, OverflowError):
                return f"output {joint} set-point {value!r:.40} is not a number"
    return ""


@dataclass
class ActivateRetry:
    """A controller whose ``activate`` raised: the first error of this run of failures (the
    fallback's reason, so it stays one fallback event), how many times in a row it failed,
    and the loop time it is tried again at."""

    error: str
    failures: int
    next_t: float

    @staticmethod
    def delay_s(failures: int) -> float:
        # the exponent is capped before the power: 2.0 ** 1024 overflows (failure 1025 of a
        # controller that never starts, ~68 min into a run, would fail the control stage)
        doublings = min(max(failures - 1, 0), 32)
        return float(min(ACTIVATE_RETRY_S * 2.0 ** doublings, ACTIVATE_RETRY_MAX_S))


def _lifecycle(call: Callable[..., object], *args: Any) -> str:
    """Run a plugin's ``activate`` / ``deactivate``; the error as text, or "" when it
    returned. A plugin's lifecycle hook that raises must not fail the whole control stage
    (every joint at zero torque) or, raising every tick, stop the run."""
    try:
        call(*args)
    except Exception as exc:
        return f"{type(exc).__name__}: {exc}"
    return ""


class ControllerManager:
    def __init__(self, config: RunConfig, registry: Registry) -> None:
        self.config = config
        self.registry = registry
        self.order = list(config.controllers.order)
        self.ramp_s = config.controllers.swap_ramp_s
        self.slots: dict[str, SlotRuntime] = {}
        self._events: list[SafetyEvent] = []
        self._partner_flags: dict[str, tuple[bool, bool]] = {}  # this tick: standby slots' (fallback, failed)
        self._lock = threading.Lock()
        self._has_pending = False  # set under the lock with a slot's pending; read per tick without it
        #: per slot, the newest gain change asked for: (version, controller name, its class, config, who);
        #: one worker per slot builds it (``_builders``), so a flood of gain changes is one build at a
        #: time and the last one wins, never a thread per command in the control process
        self._wanted: dict[str, tuple[int, str, type[Controller[Any]], Any, str]] = {}
        #: slots whose active controller's activate() raised: they run their fallback, and it
        #: is tried again on a back-off (ActivateRetry); the same for a slot's fallback and for
        #: a standby slot stepping in whose activate() raised
        self._inactive: dict[str, ActivateRetry] = {}
        self._fallback_retry: dict[str, ActivateRetry] = {}
        self._standby_retry: dict[str, ActivateRetry] = {}
        self._builders: set[str] = set()
        # versions never restart: a worker that built version n must not mistake a new change, asked
        # for after a rejection emptied ``_wanted``, for the one it built
        self._versions = itertools.count(1)
        #: per slot, the version of the built change waiting in ``pending_params``
        self._pending_version: dict[str, int] = {}
        #: per slot, the gain-change commands not answered yet: (version, command id, source).
        #: A change is answered when it is applied (``command_applied``) or refused
        #: (``command_rejected``), never when it is only queued: a build or an activation may
        #: still refuse it. Changes merged into one build share its outcome.
        self._unanswered: dict[str, list[tuple[int, str, str]]] = {}
        #: per slot, the swap command waiting for the next tick: (command id, source); answered
        #: when the swap is applied or its activation fails (the same tick), not when queued
        self._swap_refs: dict[str, tuple[str, str]] = {}
        # the safety layer's limits for both joints (a controller may command either)
        # read-only: one mapping is shared by every slot's context (and swaps reuse it)
        limits = MappingProxyType(joint_limits(config.safety, config.device, ("knee", "ankle"),
                                               config.scheduler.rate_hz))
        self._context = {
            slot: ControllerContext(slot=slot, rate_hz=config.scheduler.rate_hz, device=config.device,
                                    subject=config.subject, gait_file=config.gait, base_dir=config.base_dir,
                                    estimation=config.estimation, limits=limits)
            for slot in config.controllers.slots
        }
        for slot_name, slot in config.controllers.slots.items():
            context = self._context[slot_name]
            candidates: dict[str, Controller[Any]] = {}
            names: list[str] = []
            for spec in slot.candidates():
                if spec.type in candidates:
                    raise ControllerLoadError(f"controllers.{slot_name}: '{spec.type}' configured twice")
                candidates[spec.type] = build_controller(registry, spec, slot_name, context)
                names.append(spec.type)
            fallback = build_controller(registry, slot.fallback, slot_name, context) if slot.fallback else None
            self.slots[slot_name] = SlotRuntime(slot_name, candidates, names, slot.type, fallback)
        self._check_claims()
        # any candidate that may take over other slots (otherwise the tick skips the standby scan)
        self._takeover = any(c.takes_over_slots for s in self.slots.values() for c in s.candidates.values())

    # ----- claims --------------------------------------------------------
    def _check_claims(self) -> None:
        owner: dict[str, str] = {}
        for slot in self.slots.values():
            slot_joints: set[str] = set()
            for name, ctrl in slot.candidates.items():
                joints = set(ctrl.commanded_joints())
                unknown = joints - {"knee", "ankle"}
                if unknown:
                    raise ControllerLoadError(f"controllers.{slot.name}: '{name}' commands unknown joints {sorted(unknown)}")
                # a controller built to take over other slots' joints (Controller.takes_over_slots):
                # those slots stand by while it is active (see _standby), not a double claim
                if ctrl.takes_over_slots:
                    joints = {j for j in joints if j not in self.slots or j == slot.name}
                slot_joints |= joints
            for joint in slot_joints:
                if joint in owner:
                    raise ControllerLoadError(
                        f"joint '{joint}' is claimed by controllers.{owner[joint]} and controllers.{slot.name}: "
                        "two controllers may not command the same joint")
                owner[joint] = slot.name

    def takeovers(self) -> dict[str, dict[str, list[str]]]:
        """Per slot, its candidates that take over other slots, with those slots (which stand
        by while that candidate is active and not on its fallback)."""
        out: dict[str, dict[str, list[str]]] = {}
        for slot in self.slots.values():
            for name, ctrl in slot.candidates.items():
                if ctrl.takes_over_slots:
                    taken = [j for j in ctrl.commanded_joints() if j != slot.name and j in self.slots]
                    if taken:
                        out.setdefault(slot.name, {})[name] = taken
        return out

    def _standby(self) -> set[str]:
        """Slots whose joint another slot's active controller commands (a multi-joint one)."""
        return {j for s in self.slots.values() if s.active.takes_over_slots
                for j in s.active.commanded_joints() if j != s.name and j in self.slots}

    def _owner_on_fallback(self, slot_name: str) -> bool:
        """Whether the controller that takes over ``slot_name`` is on its fallback (so that
        slot has stepped in)."""
        for s in self.slots.values():
            if s.fallback_active and s.active.takes_over_slots and slot_name in s.active.commanded_joints():
                return True
        return False

    def joint_names(self) -> tuple[str, ...]:
        joints = [j for s in self.slots.values() for j in s.active.commanded_joints()]
        return tuple(j for j in ("knee", "ankle") if j in joints)

    def controller_names(self) -> dict[str, list[str]]:
        return {name: list(slot.names) for name, slot in self.slots.items()}

    # ----- lifecycle ----------------------------------------------------
    def activate(self, state: EstimatedState, t: float | None = None) -> None:
        """At the first tick (``t``, the loop's time; the state's by default). A controller
        whose ``activate`` raises is not run: its slot's fallback takes over and activation
        is tried again after ACTIVATE_RETRY_S, the wait doubling to ACTIVATE_RETRY_MAX_S
        (before: the control stage failed every tick and the run stopped 25 ticks in; then:
        tried every tick, a slow failing build costing its time each tick)."""
        now = state.t_s if t is None else t
        for slot in self.slots.values():
            self._try_activate(self._inactive, slot, slot.active, slot.active_name, state, now, "its fallback runs")

    def _try_activate(self, retries: dict[str, ActivateRetry], slot: SlotRuntime, ctrl: Controller[Any],
                      name: str, state: EstimatedState, t: float, meanwhile: str) -> str:
        """Activate ``ctrl`` unless its back-off in ``retries`` is still running: "" when it
        started, else the first error of its failures in a row. Each failure is one event
        with its own error, its count and the next try, so a controller that never starts
        writes one event per ACTIVATE_RETRY_MAX_S at most, not one a tick."""
        retry = retries.get(slot.name)
        if retry is not None and t + _CLOCK_EPS_S < retry.next_t:
            return retry.error
        error = _lifecycle(ctrl.activate, state)
        if not error:
            if retry is not None:
                del retries[slot.name]
            return ""
        failures = 1 if retry is None else retry.failures + 1
        delay = ActivateRetry.delay_s(failures)
        retries[slot.name] = ActivateRetry(error if retry is None else retry.error, failures, t + delay)
        again = "" if failures == 1 else f" again (failure {failures} in a row)"
        self._events.append(SafetyEvent(t, "activate_failed", f"{slot.name}: {name} could not be activated{again}; "
                                        f"{meanwhile}, next try in {delay:g} s ({error})"[:192]))
        return retries[slot.name].error

    def deactivate(self) -> None:
        """At the end of the run: every controller that is active is told, and one that
        raises is an event, never an exception (the run's summary must still be written)."""
        with self._lock:  # gain changes still being built or waiting, swaps not reached: never applied
            for slot_name in list(self._unanswered):
                self._answer_params(slot_name, 2**62, math.nan, "the run ended before it was applied")
            for ref, source in self._swap_refs.values():
                self._events.append(SafetyEvent(math.nan, "command_rejected",
                                                f"{ref} swap: the run ended before it was applied", source, ref))
            self._swap_refs.clear()
        for slot in self.slots.values():
            owed = [] if slot.name in self._inactive else [slot.active]
            owed += [slot.ramp.previous] if slot.ramp is not None else []
            if slot.fallback_live and slot.fallback is not None:
                owed.append(slot.fallback)
                slot.fallback_live = False
            slot.ramp = None
            for ctrl in owed:
                self._deactivate(slot, ctrl, math.nan)

    def _deactivate(self, slot: SlotRuntime, ctrl: Controller[Any], t: float) -> None:
        error = _lifecycle(ctrl.deactivate)
        if error:
            self._events.append(SafetyEvent(t, "deactivate_failed",
                                            f"{slot.name}: {type(ctrl).__name__}.deactivate raised {error}"))

    # ----- swaps (requested off the loop or from a command) -------------
    def request_swap(self, slot_name: str, type_name: str, who: str, ref: str = "", source: str = "") -> str | None:
        """Queue a swap for the next tick; returns an error message or None. With ``ref``
        (the command's id) its outcome is answered as an event naming it once applied or
        refused (None here means queued)."""
        slot = self.slots.get(slot_name)
        if slot is None:
            return f"no controller slot '{slot_name}' (slots: {', '.join(self.slots)})"
        if type_name not in slot.candidates:
            return f"'{type_name}' is not configured for slot '{slot_name}' (configured: {', '.join(slot.names)})"
        if type_name == slot.active_name:
            return f"'{type_name}' is already active in slot '{slot_name}'"
        with self._lock:
            replaced = self._swap_refs.pop(slot_name, None)
            if replaced is not None:  # two swaps before a tick: the later one wins
                self._events.append(SafetyEvent(math.nan, "command_rejected", f"{replaced[0]} swap: replaced by a "
                                                f"later swap to {type_name} before it was applied", *replaced[::-1]))
            slot.pending = (type_name, slot.candidates[type_name], who)
            if ref:
                self._swap_refs[slot_name] = (ref, source)
            self._has_pending = True
        return None

    def request_params(self, slot_name: str, params: dict[str, Any], who: str, type_name: str = "",
                       ref: str = "", source: str = "") -> str | None:
        """Validate new parameters now; build the instance in a worker thread; apply when ready.

        ``type_name`` (optional) is the controller the parameters were chosen for: a slot that
        runs another one refuses them (a swap may have happened since the sender looked).
        Changes asked for while one is being built are merged into the next build, newest
        value per field. With ``ref`` (the command's id) the outcome is answered later as a
        ``command_applied`` / ``command_rejected`` event naming it (from ``source``): None
        here means queued, not applied."""
        slot = self.slots.get(slot_name)
        if slot is None:
            return f"no controller slot '{slot_name}'"
        active_name = slot.active_name
        if type_name and type_name != active_name:
            return f"parameters for '{type_name}', but slot '{slot_name}' runs '{active_name}'"
        current = slot.active
        with self._lock:
            wanted = self._wanted.get(slot_name)
        # asked for but not active yet: the next change adds to that one
        base = wanted[3] if wanted is not None and wanted[1] == active_name else current.config
        merged = {**base.model_dump(), **params}
        try:
            new_config = type(current).Config.model_validate(merged)
        except Exception as exc:
            return f"invalid parameters for {active_name}: {exc}"
        with self._lock:
            version = next(self._versions)
            self._wanted[slot_name] = (version, active_name, type(current), new_config, who)
            if ref:
                self._unanswered.setdefault(slot_name, []).append((version, ref, source))
            if slot_name in self._builders:
                return None  # the running worker builds this one next
            self._builders.add(slot_name)
        threading.Thread(target=self._build_params, args=(slot_name,), name=f"prepare-{slot_name}",
                         daemon=True).start()
        return None

    def _build_params(self, slot_name: str) -> None:
        """The slot's gain-change worker: builds the newest wanted change until none is newer."""
        slot = self.slots[slot_name]
        built = 0
        while True:
            with self._lock:
                wanted = self._wanted.get(slot_name)
                if wanted is None or wanted[0] == built:
                    self._builders.discard(slot_name)
                    return
            version, name, cls, config, who = wanted
            built = version
            try:
                ctrl = cls(config, slot_name)
                ctrl.configure(self._context[slot_name])
            except Exception as exc:
                with self._lock:
                    self._events.append(SafetyEvent(math.nan, "params_rejected",
                                                    f"{slot_name}: version {version}: {exc}"[:192], who))
                    self._answer_params(slot_name, version, math.nan, f"cannot be built: {exc}")
                    if self._wanted.get(slot_name, (0,))[0] == version:
                        del self._wanted[slot_name]  # nothing newer: the next change starts from the active one
                continue
            with self._lock:
                superseded = slot.pending_params
                if superseded is not None and superseded[0] != name:
                    # a change built for the controller swapped out, not yet applied: answered
                    # refused now, so the newer build's answer cannot claim it applied
                    self._answer_params(slot_name, self._pending_version.get(slot_name), math.nan,
                                        f"swapped out: {superseded[0]} is no longer the slot's controller")
                slot.pending_params = (name, ctrl, who)
                self._pending_version[slot_name] = version
                self._has_pending = True

    def _answer_params(self, slot_name: str, version: int | None, t: float, refused: str = "") -> None:
        """Answer the gain-change commands of ``slot_name`` up to ``version`` (the ones merged
        into the change that was applied or refused). Called with the lock held."""
        waiting = self._unanswered.get(slot_name)
        if not waiting or version is None:
            return
        done = [w for w in waiting if w[0] <= version]
        self._unanswered[slot_name] = [w for w in waiting if w[0] > version]
        kind = "command_rejected" if refused else "command_applied"
        for _version, ref, source in done:
            self._events.append(SafetyEvent(t, kind, f"{ref} set_params{': ' + refused if refused else ''}"[:192],
                                            source, ref))

    def _forget_wanted(self, slot_name: str, version: int | None) -> None:
        with self._lock:
            wanted = self._wanted.get(slot_name)
            if wanted is not None and wanted[0] == version:
                del self._wanted[slot_name]

    def apply_pending(self, t: float, state: EstimatedState) -> None:
        """Between ticks: activate queued controllers atomically."""
        if not self._has_pending:  # the common tick; a request racing this is applied next tick
            return
        with self._lock:
            # swaps first: a gain change for the controller swapped out is then refused
            pending = [(s, s.pending, False) for s in self.slots.values() if s.pending is not None]
            pending += [(s, s.pending_params, True) for s in self.slots.values() if s.pending_params is not None]
            versions = dict(self._pending_version)
            self._pending_version.clear()
            swap_refs, self._swap_refs = self._swap_refs, {}
            for slot in self.slots.values():
                slot.pending = slot.pending_params = None
            self._has_pending = False
        for slot, item, is_params in pending:
            assert item is not None
            name, ctrl, who = item
            previous = slot.active
            old_name = slot.active_name
            if is_params:
                # applied or refused, this change is done: the next one starts from the controller
                # that runs (a refused change must not come back merged into a later one)
                self._forget_wanted(slot.name, versions.get(slot.name))
            version = versions.get(slot.name) if is_params else None
            if is_params and name != old_name:
                why = f"the change was for {name}, which was swapped out for {old_name}"
                self._events.append(SafetyEvent(t, "params_rejected", f"{slot.name}: version {version}: {why}", who))
                with self._lock:
                    self._answer_params(slot.name, version, t, why)
                continue
            error = _lifecycle(ctrl.activate, state)
            swap_ref = None if is_params else swap_refs.get(slot.name)
            if error:  # the slot keeps the controller it has; the other slots are untouched
                kind = "swap_failed" if old_name != name else "params_rejected"
                change = f" version {version}" if is_params else ""
                self._events.append(SafetyEvent(t, kind, f"{slot.name}: {name}{change} could not be activated "
                                                f"({error}); {old_name} stays in control"[:192], who))
                if is_params:
                    with self._lock:
                        self._answer_params(slot.name, version, t, f"could not be activated ({error})")
                elif swap_ref is not None:
                    self._events.append(SafetyEvent(t, "command_rejected", f"{swap_ref[0]} swap: {name} could not "
                                                    f"be activated ({error})"[:192], swap_ref[1], swap_ref[0]))
                continue
            slot.candidates[name] = ctrl
            slot.active_name = name
            self._inactive.pop(slot.name, None)
            if previous is not ctrl and self.ramp_s > 0:
                if slot.ramp is not None and slot.ramp.previous is not ctrl:
                    self._deactivate(slot, slot.ramp.previous, t)  # a swap during a ramp: that one is out now
                slot.ramp = Ramp(previous, t, self.ramp_s)
            elif previous is not ctrl:
                self._deactivate(slot, previous, t)
            kind = "swap" if old_name != name else "params_applied"
            change = f" (version {version})" if is_params else ""
            self._events.append(SafetyEvent(t, kind, f"{slot.name}: {old_name} -> {name}{change}", who))
            if is_params:
                with self._lock:
                    self._answer_params(slot.name, version, t)
            elif swap_ref is not None:
                self._events.append(SafetyEvent(t, "command_applied", f"{swap_ref[0]} swap", swap_ref[1], swap_ref[0]))

    # ----- per tick -----------------------------------------------------
    def update(self, base: ControlInputs, unusable: frozenset[str]) -> TickDecision:
        return self.update_from(base.t_s, base.dt_s, base.state, base.sensors, base.applied_nm, unusable)

    def update_from(self, t_s: float, dt_s: float, state: EstimatedState, sensors: SensorFrame,
                    applied: Mapping[str, float], unusable: frozenset[str]) -> TickDecision:
        """:meth:`update` from the inputs' fields (the loop's tick: no base ``ControlInputs``
        is built only to be taken apart; each slot gets its own)."""
        torques: dict[str, float] = {}
        outputs: dict[str, ControllerOutput] = {}
        decision = TickDecision(torques, outputs)
        # without a take-over candidate no slot stands by and no partner steps in (only
        # _fallback_with_standby sets partner flags): the per-slot bookkeeping is skipped
        takeover = self._takeover
        slots = self.slots
        if not takeover:
            self._update_plain(t_s, dt_s, state, sensors, applied, unusable, decision)
            return decision
        standby = self._standby()
        for slot_name in self.order:
            if takeover and slot_name in standby:
                # back to standby only while the controller that took it over runs: a slot that
                # stepped in was activated once, and must not be activated again every tick
                if not self._owner_on_fallback(slot_name):
                    slots[slot_name].standing_by = True
                    if self._standby_retry:
                        self._standby_retry.pop(slot_name, None)
                continue
            slot = slots[slot_name]
            inputs = ControlInputs(t_s, dt_s, state, sensors, dict(torques), applied)
            if takeover:
                self._partner_flags = {}
            output, used_fallback, failed = self._run_slot(slot, inputs, unusable, standby)
            if takeover:
                for partner, (used, bad) in self._partner_flags.items():  # standby slots that stepped in
                    if used:
                        decision.fallback_slots.add(partner)
                    if bad:
                        decision.failed_slots.add(partner)
            if slot.ramp is not None:
                output = self._blend(slot, inputs, output)
            for joint in slot.active.commanded_joints():
                torques[joint] = output.torque_nm.get(joint, 0.0)
            outputs[slot_name] = output
            if used_fallback:
                decision.fallback_slots.add(slot_name)
            if failed:
                decision.failed_slots.add(slot_name)
        return decision

    def _update_plain(self, t_s: float, dt_s: float, state: EstimatedState, sensors: SensorFrame,
                      applied: Mapping[str, float], unusable: frozenset[str], decision: TickDecision) -> None:
        """:meth:`update_from` without a take-over candidate (no slot stands by, no partner
        flags): :meth:`_run_slot` inlined, the inputs from their maker, and the active
        controller's ``commanded_joints()`` asked once a slot (it is fixed per instance: the
        loader checks the claims once). Each branch is _run_slot's, in its order."""
        torques, outputs = decision.torques, decision.outputs
        slots = self.slots
        inactive = self._inactive
        for slot_name in self.order:
            slot = slots[slot_name]
            active = slot.candidates[slot.active_name]
            joints = active.commanded_joints()
            inputs = _make_inputs(t_s, dt_s, state, sensors, dict(torques), applied)
            if (unusable and active.needs & unusable) or (inactive and slot_name in inactive):
                output, used_fallback, failed = self._run_slot(slot, inputs, unusable)  # its own paths
            else:
                reason = ""
                used_fallback = failed = False
                try:
                    output = active.update(inputs)
                    if not output.ok:
                        reason = output.reason or f"controller reported failure (qp status {QpStatus(output.qp_status).name})"
                        failed = True
                    elif not _finite(output.torque_nm, joints):
                        reason = "non-finite torque"
                        failed = True
                    elif why := _unrecordable(output):
                        reason = why
                        failed = True
                    elif slot.fallback_active:
                        self._leave_fallback(slot, t_s)
                except Exception as exc:
                    reason = f"{type(exc).__name__}: {exc}"
                    failed = True
                if failed:
                    output, used_fallback, failed = self._fallback_output(slot, inputs, reason, joints, True)
            if slot.ramp is not None:
                output = self._blend(slot, inputs, output)
            if slot.candidates[slot.active_name] is not active:  # never in a tick today; as update_from asks
                joints = slot.active.commanded_joints()
            for joint in joints:
                torques[joint] = output.torque_nm.get(joint, 0.0)
            outputs[slot_name] = output
            if used_fallback:
                decision.fallback_slots.add(slot_name)
            if failed:
                decision.failed_slots.add(slot_name)

    def _run_slot(self, slot: SlotRuntime, inputs: ControlInputs, unusable: frozenset[str],
                  standby: set[str] | frozenset[str] = frozenset()) -> tuple[ControllerOutput, bool, bool]:
        active = slot.candidates[slot.active_name]  # slot.active without the property call
        joints = active.commanded_joints()
        not_started = ""
        if self._inactive and slot.name in self._inactive:
            not_started = self._try_activate(self._inactive, slot, active, slot.active_name, inputs.state,
                                             inputs.t_s, "its fallback runs")
        missing = active.needs & unusable if unusable else unusable  # the common tick: nothing unusable
        reason = ""
        failed = False
        if not_started:  # never run a controller that did not start: its fallback until the next try
            reason = f"could not be activated: {not_started}"
            failed = True
        elif missing:
            reason = f"inputs unusable: {', '.join(sorted(missing))}"
        else:
            try:
                output = active.update(inputs)
                if not output.ok:
                    reason = output.reason or f"controller reported failure (qp status {QpStatus(output.qp_status).name})"
                    failed = True
                elif not _finite(output.torque_nm, joints):
                    reason = "non-finite torque"
                    failed = True
                elif why := _unrecordable(output):
                    reason = why
                    failed = True
                else:
                    if slot.fallback_active:
                        self._leave_fallback(slot, inputs.t_s)
                    return output, False, False
            except Exception as exc:
                reason = f"{type(exc).__name__}: {exc}"
                failed = True
        if standby and slot.active.takes_over_slots:
            return self._fallback_with_standby(slot, inputs, reason, joints, failed, standby, unusable)
        return self._fallback_output(slot, inputs, reason, joints, failed)

    def _fallback_with_standby(self, slot: SlotRuntime, inputs: ControlInputs, reason: str,
                               joints: tuple[str, ...], failed: bool, standby: set[str] | frozenset[str],
                               unusable: frozenset[str]) -> tuple[ControllerOutput, bool, bool]:
        """A controller that took over other slots failed: in update order, its own slot runs
        its fallback and each standby slot of a joint that fallback does not command runs as
        usual (its own fallback included), each seeing the torques decided before it (e.g. the
        ankle PD, then the knee QP). One output for all the failed controller's joints; its
        CLF / QP fields are those of the first QP among them."""
        own = set(slot.fallback.commanded_joints()) if slot.fallback is not None else set()
        known = dict(inputs.known_torques_nm)
        merged: dict[str, float] = {}
        parts: list[ControllerOutput] = []
        result: tuple[ControllerOutput, bool, bool] | None = None
        for name in self.order:
            if name == slot.name:
                sub = ControlInputs(inputs.t_s, inputs.dt_s, inputs.state, inputs.sensors, dict(known), inputs.applied_nm)
                result = self._fallback_output(slot, sub, reason, tuple(j for j in joints if j in own), failed)
                out, ran = result[0], own
            elif name in standby and name in joints and name not in own:
                partner = self.slots[name]
                sub = ControlInputs(inputs.t_s, inputs.dt_s, inputs.state, inputs.sensors, dict(known), inputs.applied_nm)
                error = ""
                if partner.standing_by:  # steps in: start from the measured state (bumpless)
                    error = self._try_activate(self._standby_retry, partner, partner.active, partner.active_name,
                                               inputs.state, inputs.t_s, "its fallback runs")
                    partner.standing_by = bool(error)  # not started: tried again after its back-off
                    if not error and self._inactive:
                        # started now: a failed first activation's back-off no longer applies
                        self._inactive.pop(partner.name, None)
                if error:
                    out, used, bad = self._fallback_output(
                        partner, sub, f"could not be activated: {error}", partner.active.commanded_joints(), True)
                else:
                    out, used, bad = self._run_slot(partner, sub, unusable)
                self._partner_flags[name] = (used, bad)
                ran = set(partner.active.commanded_joints())
            else:
                continue
            for joint in ran:
                known[joint] = merged[joint] = out.torque_nm.get(joint, 0.0)
            parts.append(out)
        assert result is not None
        primary = next((o for o in parts if o.qp_status != QpStatus.NOT_APPLICABLE), result[0])
        desired = {k: v for o in parts for k, v in o.desired_rad.items()}
        desired_vel = {k: v for o in parts for k, v in o.desired_vel_rad_s.items()}
        return (dataclasses.replace(primary, torque_nm=merged, desired_rad=desired, desired_vel_rad_s=desired_vel,
                                    ok=result[0].ok, reason=result[0].reason), result[1], result[2])

    def _fallback_output(self, slot: SlotRuntime, inputs: ControlInputs, reason: str,
                         joints: tuple[str, ...], failed: bool) -> tuple[ControllerOutput, bool, bool]:
        if not slot.fallback_active or slot.fallback_reason != reason:
            self._events.append(SafetyEvent(inputs.t_s, "fallback",
                                            f"{slot.name}: {slot.active_name} -> fallback ({reason})"))
        slot.fallback_active = True
        slot.fallback_reason = reason
        fallback = slot.fallback
        if fallback is not None and not slot.fallback_live:
            # a fallback whose activate raises is not run (it never started from the measured
            # state): zero torque for this slot, and activation is tried again after its back-off
            error = self._try_activate(self._fallback_retry, slot, fallback, f"its fallback {type(fallback).__name__}",
                                       inputs.state, inputs.t_s, "zero torque")
            if error:
                reason = f"fallback could not be activated: {error}"
            else:
                slot.fallback_live = True
        if fallback is not None and slot.fallback_live:
            try:
                output = fallback.update(inputs)
                if output.ok and _finite(output.torque_nm, joints) and not _unrecordable(output):
                    slot.fallback_failed = False
                    return output, True, failed
            except Exception as exc:
                reason = f"fallback failed too: {type(exc).__name__}: {exc}"
        if not slot.fallback_failed:
            self._events.append(SafetyEvent(inputs.t_s, "fallback_failed", f"{slot.name}: {reason}; zero torque"))
        slot.fallback_failed = True
        return ControllerOutput(dict.fromkeys(joints, 0.0), ok=False, reason=reason), True, True

    def _leave_fallback(self, slot: SlotRuntime, t: float) -> None:
        if slot.fallback_active:
            if self._fallback_retry:  # the next time it is needed, its activation is tried at once
                self._fallback_retry.pop(slot.name, None)
            slot.fallback_active = False
            slot.fallback_failed = False
            slot.fallback_reason = ""
            self._events.append(SafetyEvent(t, "fallback_cleared", f"{slot.name}: {slot.active_name} back in control"))
            if slot.fallback is not None and slot.fallback_live:
                slot.fallback_live = False
                # guarded: raising here would discard the active controller's good output and
                # send the slot back to its fallback, every tick
                self._deactivate(slot, slot.fallback, t)

    def _blend(self, slot: SlotRuntime, inputs: ControlInputs, new: ControllerOutput) -> ControllerOutput:
        ramp = slot.ramp
        assert ramp is not None
        alpha = min(1.0, (inputs.t_s - ramp.start_t) / ramp.duration_s) if ramp.duration_s > 0 else 1.0
        if alpha >= 1.0:
            slot.ramp = None  # first: a deactivate that raises must not leave the ramp (and fail every tick)
            self._deactivate(slot, ramp.previous, inputs.t_s)
            return new
        try:
            old = ramp.previous.update(inputs)
            old_torque = old.torque_nm if old.ok else {}
        except Exception:
            old_torque = {}
        blended = {
            joint: (1.0 - alpha) * old_torque.get(joint, value) + alpha * value
            if math.isfinite(old_torque.get(joint, value)) else value
            for joint, value in new.torque_nm.items()
        }
        return dataclasses.replace(new, torque_nm=blended)

    def drain_events(self) -> list[SafetyEvent]:
        if not self._events:  # the common tick; an append racing this is drained next tick
            return []
        with self._lock:
            events, self._events = self._events, []
        return events
