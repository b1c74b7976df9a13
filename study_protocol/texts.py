"""Placeholders in a protocol's Markdown texts (consent, instructions, debrief, screened out), filled by
the server from the participant's schedule, so that a text never states a count the schedule does not
give.

    There are {drives} drives ({practice_drives} for practice, then {trials} that count).

- `{drives}`: every drive the participant does, the practice drives included (the length of their
  schedule: `schedule.practice_trials + schedule.trials`);
- `{practice_drives}`: the practice drives (`schedule.practice_trials`);
- `{trials}`: the drives that count, after the practice (`schedule.trials`).

`{{` and `}}` write a literal `{` and `}`. Any other `{word}` (an unknown or misspelt placeholder, also
with spaces inside the braces) is refused when the protocol is loaded, with the file named; a brace
that does not enclose a word (`{`, `{a=b}`) is text as written.
"""

from __future__ import annotations

import re

PLACEHOLDERS: dict[str, str] = {
    "drives": "every drive the participant does, the practice drives included",
    "practice_drives": "the practice drives, before the drives that count",
    "trials": "the drives that count (analysed), after the practice",
}

# a literal brace, or a candidate placeholder: a word in braces, spaces allowed (and then refused)
_TOKEN = re.compile(r"\{\{|\}\}|\{(\s*\w+\s*)\}")


def unknown_placeholders(text: str) -> list[str]:
    """The `{...}` of `text` that are not placeholders (each as written, in order of appearance)."""
    return [m.group(0) for m in _TOKEN.finditer(text) if m.group(1) is not None and m.group(1) not in PLACEHOLDERS]


def describe_unknown(found: list[str]) -> str:
    """One line for the unknown placeholders `found` (unknown_placeholders)."""
    known = ", ".join("{" + name + "}" for name in PLACEHOLDERS)
    return (f"unknown placeholder {', '.join(dict.fromkeys(found))}; the placeholders are {known} "
            f"(write {{{{ and }}}} for a literal brace)")


def values(drives: int, practice_drives: int) -> dict[str, int]:
    """The placeholders' values for a schedule of `drives` drives, `practice_drives` of them practice."""
    return {"drives": int(drives), "practice_drives": int(practice_drives),
            "trials": int(drives) - int(practice_drives)}


def protocol_values(protocol) -> dict[str, int]:
    """The placeholders' values every participant of `protocol` gets (every schedule has this shape)."""
    s = protocol.schedule
    return values(s.practice_trials + s.trials, s.practice_trials)


def fill(text: str, filled: dict[str, int]) -> str:
    """`text` with its placeholders replaced and `{{`, `}}` made single braces. A `{word}` that is not
    a placeholder (a text stored before placeholders were checked) is left as written."""

    def one(m: re.Match) -> str:
        token = m.group(0)
        if token == "{{":
            return "{"
        if token == "}}":
            return "}"
        name = m.group(1)
        return str(filled[name]) if name in filled else token

    return _TOKEN.sub(one, text)
