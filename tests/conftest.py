import os
from collections.abc import Iterator

import pytest
from services import cluster

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(scope="session")
def pg_server() -> Iterator[str]:
    """Base URL (no database) of a throwaway PostgreSQL cluster, one per xdist worker."""
    with cluster() as c:
        yield c.url
