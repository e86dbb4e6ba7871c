"""Where the server's files that are not Python live: the console's page (web/) and the
database's migrations (migrations/). A checkout has them at the top of the repository;
an installed wheel carries them inside the server package (pyproject.toml's
package-dir), which is looked at first."""

from __future__ import annotations

from pathlib import Path

_HERE = Path(__file__).resolve().parent


def shipped(name: str) -> Path:
    """The folder ``name``: the installed package's copy, else the checkout's."""
    installed = _HERE / name
    return installed if installed.is_dir() else _HERE.parent / name
