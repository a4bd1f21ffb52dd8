"""The ``builds`` note at the top of REPORT.md: which section came from which build.

``hqm report`` writes the whole file; ``hqm report --platoons`` and ``hqm report --forecast``
each replace one marked section of it from runs already made, possibly by a later build. The
note (between :data:`NOTE_BEGIN` and :data:`NOTE_END`, right under the title) keeps one line per
such section, keyed by ``<!-- note: KEY -->``; each command replaces only its own line, so a
later ``--platoons`` keeps what ``--forecast`` said and the other way round. A note of the first
form (one paragraph, written by ``--platoons`` before there were keys) is read as the platoons
line, with its date.
"""

from __future__ import annotations

import re

NOTE_BEGIN = "<!-- builds: begin -->"
NOTE_END = "<!-- builds: end -->"
ORDER = ("forecast", "platoons")
_KEYED = re.compile(r"^> - <!-- note: (?P<key>[a-z_]+) -->(?P<text>.*)$", re.M)
_OLD_PLATOONS = re.compile(r"made on (?P<d>\S+ \S+) UTC by `hqm report\s+--platoons`")
_COUNT = {1: "Two", 2: "Three", 3: "Four"}


def platoons_line(created: str) -> str:
    return (
        "The section *Hard platoons (issue 11) — this build* (figures `platoons_*.png`, numbers "
        f"`platoons.json`) was made on {created} UTC by `hqm report --platoons` from the "
        "hard-platoon runs it lists."
    )


def _lines(note: str) -> dict[str, str]:
    got = {m["key"]: m["text"] for m in _KEYED.finditer(note)}
    if not got and (m := _OLD_PLATOONS.search(note)):
        got["platoons"] = platoons_line(m["d"])
    return got


def with_builds_note(md: str, key: str, line: str) -> str:
    """``md`` with its builds note saying ``line`` for section ``key`` (the others kept)."""
    lines: dict[str, str] = {}
    if NOTE_BEGIN in md and NOTE_END in md:
        i, j = md.index(NOTE_BEGIN), md.index(NOTE_END) + len(NOTE_END)
        lines = _lines(md[i:j])
        md = md[:i] + md[j + 1 :]
    head, sep, rest = md.partition("\n")
    if not head.startswith("# "):
        return md
    lines[key] = line
    keys = sorted(lines, key=lambda k: (ORDER.index(k) if k in ORDER else len(ORDER), k))
    note = (
        f"{NOTE_BEGIN}\n> **{_COUNT.get(len(lines), 'Several')} builds in this file.** "
        "Everything outside the section(s) named below is from the build and the `hqm report` "
        "command named in the next paragraph.\n>\n"
        + "".join(f"> - <!-- note: {k} -->{lines[k]}\n" for k in keys)
        + f"{NOTE_END}\n"
    )
    return head + sep + note + rest
