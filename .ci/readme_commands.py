"""Print the command of one of README.md's marked code blocks, so CI runs exactly what the README says.

A marked block is a fenced ```bash block right after a line `<!-- ci: NAME -->`; its lines (without the fences)
are the command. `python3 .ci/readme_commands.py NAME [README]` prints it; it fails, naming the marker,
unless README holds exactly one such block. Standard library only: it runs before anything is installed.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

MARKER = re.compile(r"^<!--\s*ci:\s*([\w-]+)\s*-->\s*$")


def blocks(text: str) -> dict[str, list[str]]:
    """{name: [command text, ...]} of the marked blocks of a Markdown text."""
    found: dict[str, list[str]] = {}
    lines = text.splitlines()
    for i, line in enumerate(lines):
        m = MARKER.match(line)
        if not m:
            continue
        if i + 1 >= len(lines) or not lines[i + 1].startswith("```"):
            raise ValueError(f"line {i + 1}: the marker {line.strip()!r} is not followed by a code block")
        end = next((j for j in range(i + 2, len(lines)) if lines[j].startswith("```")), None)
        if end is None:
            raise ValueError(f"line {i + 2}: the code block after {line.strip()!r} is not closed")
        found.setdefault(m.group(1), []).append("\n".join(lines[i + 2:end]).strip())
    return found


def command(name: str, text: str) -> str:
    """The command of the one block marked `name` (ValueError if there is none or more than one)."""
    cmds = blocks(text).get(name, [])
    if len(cmds) != 1 or not cmds[0]:
        raise ValueError(f"README needs exactly one non-empty code block after '<!-- ci: {name} -->', "
                         f"found {len(cmds)}")
    return cmds[0]


def main(argv: list[str]) -> int:
    if len(argv) not in (1, 2):
        print("usage: python3 .ci/readme_commands.py NAME [README.md]", file=sys.stderr)
        return 2
    readme = Path(argv[1] if len(argv) == 2 else Path(__file__).resolve().parent.parent / "README.md")
    try:
        print(command(argv[0], readme.read_text()))
    except (OSError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
