"""Operator commands: a tagged union, validated at the edge.

Every command is one msgspec ``Struct`` tagged by ``cmd``; a datagram that is
not exactly one of them (unknown command, unknown or missing field, wrong
type, a string over its limit, nesting, an integer beyond 64 bits) is
rejected by :func:`decode_command` with a message naming the field, and never
reaches the loop's handlers. Each command carries an ``id``; the loop's
answer (``command_applied`` / ``command_rejected`` event) carries it in the
event record's ``ref`` field, which is how clients match answers.
"""

from __future__ import annotations

from typing import Annotated

import msgspec

#: Limits that keep every field inside the event record it ends up in.
ID_MAX = 40
WHO_MAX = 32
NOTE_MAX = 160
NAME_MAX = 64
MAX_DATAGRAM = 8192

CommandId = Annotated[str, msgspec.Meta(max_length=ID_MAX)]
Who = Annotated[str, msgspec.Meta(max_length=WHO_MAX)]
Note = Annotated[str, msgspec.Meta(max_length=NOTE_MAX)]
Name = Annotated[str, msgspec.Meta(min_length=1, max_length=NAME_MAX)]
ParamValue = float | int | bool | str
MetaValue = Annotated[str, msgspec.Meta(max_length=NOTE_MAX)] | float | int | bool | None


class CommandBase(msgspec.Struct, tag_field="cmd", forbid_unknown_fields=True, frozen=True, kw_only=True):
    id: CommandId = ""
    who: Who = "unknown"


class Estop(CommandBase, tag="estop", frozen=True):
    reason: Note = "e-stop requested"


class Reset(CommandBase, tag="reset", frozen=True):
    pass


class Swap(CommandBase, tag="swap", frozen=True):
    slot: Name
    type: Name


class SetParams(CommandBase, tag="set_params", frozen=True):
    slot: Name
    params: Annotated[dict[Name, ParamValue], msgspec.Meta(min_length=1, max_length=32)]
    type: Annotated[str, msgspec.Meta(max_length=NAME_MAX)] = ""


class Mark(CommandBase, tag="mark", frozen=True):
    note: Note = ""


class TrialStart(CommandBase, tag="trial_start", frozen=True):
    note: Note = ""


class TrialStop(CommandBase, tag="trial_stop", frozen=True):
    note: Note = ""


class TrialMeta(CommandBase, tag="trial_meta", frozen=True):
    fields: Annotated[dict[Name, MetaValue], msgspec.Meta(max_length=16)]


class Stop(CommandBase, tag="stop", frozen=True):
    pass


Command = Estop | Reset | Swap | SetParams | Mark | TrialStart | TrialStop | TrialMeta | Stop
COMMAND_TYPES: dict[str, type[CommandBase]] = {
    cls.__struct_config__.tag: cls  # type: ignore[misc]
    for cls in (Estop, Reset, Swap, SetParams, Mark, TrialStart, TrialStop, TrialMeta, Stop)
}
COMMANDS = frozenset(COMMAND_TYPES)

_DECODER = msgspec.json.Decoder(Command)
_ENCODER = msgspec.json.Encoder()


class CommandError(ValueError):
    """A datagram that is not a valid command (the message names the field)."""


def decode_command(raw: bytes) -> Command:
    """The command in ``raw``, or :class:`CommandError`. Never raises anything else."""
    if len(raw) > MAX_DATAGRAM:
        raise CommandError(f"command is {len(raw)} bytes, more than {MAX_DATAGRAM}")
    try:
        return _DECODER.decode(raw)
    except msgspec.ValidationError as exc:
        if str(exc).endswith("`$.cmd`") or "missing required field `cmd`" in str(exc):
            raise CommandError(f"unknown command ({exc}; known: {', '.join(sorted(COMMANDS))})") from None
        raise CommandError(f"invalid command: {exc}") from None
    except msgspec.DecodeError as exc:
        raise CommandError(f"command is not JSON: {exc}") from None
    except (RecursionError, ValueError, OverflowError) as exc:  # defence in depth
        raise CommandError(f"command cannot be decoded: {type(exc).__name__}") from None


def build_command(cmd: str, **fields: object) -> Command:
    """A command from keyword fields, validated as the loop will validate it."""
    cls = COMMAND_TYPES.get(cmd)
    if cls is None:
        raise CommandError(f"unknown command {cmd!r} (known: {', '.join(sorted(COMMANDS))})")
    return decode_command(encode_command_fields(cmd, fields))


def encode_command_fields(cmd: str, fields: dict[str, object]) -> bytes:
    return _ENCODER.encode({"cmd": cmd, **fields})


def encode_command(command: Command) -> bytes:
    return _ENCODER.encode(command)


def command_name(command: Command | CommandBase) -> str:
    return str(type(command).__struct_config__.tag)


def command_args(command: Command | CommandBase) -> dict[str, object]:
    """The command's own fields (without ``id`` and ``who``)."""
    return {k: v for k, v in msgspec.structs.asdict(command).items() if k not in ("id", "who")}
