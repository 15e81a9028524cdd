"""Problems found in a session, and the error that carries them."""

from __future__ import annotations

from dataclasses import asdict, dataclass

__all__ = ["Problem", "SessionError"]


@dataclass(frozen=True)
class Problem:
    """One fault of a session.

    Attributes:
        file: path relative to the session folder (``"manifest.json"``, ``"frames/pose.npy"``, ``"."``).
        field: what inside the file (``"dtype"``, ``"shape"``, ``"values"``, a manifest key path...).
        expected: what the format requires, in words.
        found: what the file holds, in words.
        message: one sentence a person can act on.
        severity: ``"error"`` (the session cannot be used) or ``"warning"``.
    """

    file: str
    field: str
    expected: str
    found: str
    message: str = ""
    severity: str = "error"

    def __post_init__(self) -> None:
        if not self.message:
            object.__setattr__(self, "message", f"{self.file}: {self.field}: expected {self.expected}, found {self.found}")

    def to_dict(self) -> dict:
        return asdict(self)

    def __str__(self) -> str:
        return f"[{self.severity}] {self.file} :: {self.field}: expected {self.expected}; found {self.found}" + (
            f" ({self.message})" if self.message and not self.message.startswith(self.file) else ""
        )


class SessionError(ValueError):
    """A session folder that fails validation; ``.problems`` lists why."""

    def __init__(self, path, problems: list[Problem]):
        self.path = path
        self.problems = list(problems)
        errors = [p for p in self.problems if p.severity == "error"]
        head = f"{path}: invalid session ({len(errors)} error(s))"
        body = "\n".join(f"  - {p}" for p in errors[:20])
        more = f"\n  ... and {len(errors) - 20} more" if len(errors) > 20 else ""
        super().__init__(head + ("\n" + body if body else "") + more)
