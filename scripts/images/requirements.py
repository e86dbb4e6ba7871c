"""Prints what one role's extra installs (pyproject.toml), one requirement a line, the
project's own extras resolved: the image installs these in a layer of their own, before
the code is copied, so that an edit to the code rebuilds only the layer that copies it.

Usage: python3 requirements.py ROLE   (in the folder that holds pyproject.toml)
"""

from __future__ import annotations

import re
import sys
import tomllib
from pathlib import Path

SELF = re.compile(r"^robocopilot\[(?P<extras>[^\]]+)\]$")


def requirements(project: dict, role: str) -> list[str]:
    extras = project.get("optional-dependencies", {})
    found: list[str] = list(project.get("dependencies", []))
    seen: set[str] = set()
    todo = [role]
    while todo:
        extra = todo.pop()
        if extra in seen:
            continue
        if extra not in extras:
            raise SystemExit(f"pyproject.toml has no extra {extra!r} "
                             f"(it has: {', '.join(sorted(extras))})")
        seen.add(extra)
        for requirement in extras[extra]:
            own = SELF.match(requirement.replace(" ", ""))
            if own:
                todo.extend(own["extras"].split(","))
            elif requirement not in found:
                found.append(requirement)
    return found


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    project = tomllib.loads(Path("pyproject.toml").read_text())["project"]
    print("\n".join(requirements(project, sys.argv[1])))
