import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import settings
from playwright.sync_api import Browser, Page, sync_playwright
from services import cluster, free_port

os.environ.setdefault("MUJOCO_GL", "egl")

# Property tests check what an example computes, not how fast: on a machine busy with an
# experiment, an example that takes 0.25 ms took 316 ms once, past hypothesis's 200 ms.
settings.register_profile("suite", deadline=None)
settings.load_profile("suite")

# Debian's Chromium, headless (no browser is downloaded by a test tool).
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


@pytest.fixture(scope="session")
def pg_server() -> Iterator[str]:
    """Base URL (no database) of a throwaway PostgreSQL cluster, one per xdist worker."""
    with cluster() as c:
        yield c.url


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[dict]:
    """A migrated server data directory (SQLite) with an operator's and a control
    process's token, and a free port to serve it on (`services.ServerThread`)."""
    from server import manage
    from server.models import Role
    from server.settings import Settings

    settings = Settings(data_dir=tmp_path / "server", max_upload_bytes=50_000_000)
    manage.db_upgrade(settings)
    tokens = {role: manage.create_token(settings, role, f"t-{role.value}",
                                        operator=f"{role.value}-person")
              for role in (Role.OPERATOR, Role.CONTROL)}
    port = free_port()
    yield {"settings": settings, "tokens": tokens, "port": port,
           "url": f"http://127.0.0.1:{port}"}


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture
def expected_console_errors() -> list[str]:
    """Parts of browser errors a test provokes on purpose: the browser logs every refused
    request ("... status of 409 (Conflict)") even when the page shows it as it should."""
    return []


@pytest.fixture
def page(browser: Browser, expected_console_errors: list[str]) -> Iterator[Page]:
    """A fresh page; the test fails if the browser logged an error it did not expect."""
    context = browser.new_context(viewport={"width": 1400, "height": 1000})
    pg = context.new_page()
    errors: list[str] = []
    pg.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    pg.on("pageerror", lambda e: errors.append(str(e)))
    yield pg
    context.close()
    assert [e for e in errors if not any(x in e for x in expected_console_errors)] == [], errors
