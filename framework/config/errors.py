"""Config errors that name the file, the field path, the line and the reason."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class ConfigIssue:
    file: str
    path: str
    reason: str
    line: int | None = None

    def __str__(self) -> str:
        where = f"{self.file}:{self.line}" if self.line is not None else self.file
        field = self.path or "<top level>"
        return f"{where}: {field}: {self.reason}"


class ConfigError(Exception):
    """One or more problems in a run config; ``str()`` is the message for users."""

    def __init__(self, issues: list[ConfigIssue]) -> None:
        self.issues = issues
        super().__init__(self.message)

    @property
    def message(self) -> str:
        head = "invalid config" if len(self.issues) == 1 else f"invalid config ({len(self.issues)} problems)"
        return head + ":\n" + "\n".join(f"  {issue}" for issue in self.issues)

    @classmethod
    def single(cls, file: str, path: str, reason: str, line: int | None = None) -> ConfigError:
        return cls([ConfigIssue(file=file, path=path, reason=reason, line=line)])
