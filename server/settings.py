"""The server's one settings class: environment variables prefixed ROBOCOPILOT_."""

from __future__ import annotations

import os
from pathlib import Path

from pydantic import Field, PrivateAttr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from contract.training_presets import Preset, PresetError, load_presets


def default_data_dir() -> Path:
    """The per-user data directory (XDG on Linux), as platformdirs would choose it."""
    base = os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share"
    return Path(base) / "robocopilot"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="ROBOCOPILOT_", extra="ignore")

    data_dir: Path = Field(default_factory=default_data_dir,
                           description="holds the SQLite file and the artifact store")
    database_url: str | None = Field(
        default=None, description="SQLAlchemy URL, e.g. postgresql+psycopg://u:p@host/db; "
                                  "default: SQLite in data_dir")
    # Loopback unless configured: the API moves a robot.
    host: str = "127.0.0.1"
    port: int = Field(default=8420, ge=1, le=65535)
    # TLS served by the server itself (uvicorn's): a PEM certificate and its key, both or
    # neither. Off loopback the server needs this, or a TLS-terminating reverse proxy in
    # front of it and `robocopilot server --insecure` (server.manage.exposure_problem).
    tls_certfile: Path | None = None
    tls_keyfile: Path | None = None
    # Behind a reverse proxy every client has the proxy's address: the addresses (or "*")
    # whose X-Forwarded-For / X-Forwarded-Proto are believed, so the login limiter counts
    # each client on its own. Empty: none (a client could forge its address).
    forwarded_allow_ips: list[str] = Field(default_factory=list)
    max_upload_bytes: int = Field(default=4 << 30, gt=0)
    # A live camera frame (JPEG) from a control process; kept in memory, the latest only.
    max_frame_bytes: int = Field(default=1 << 20, gt=0)
    # Every other request body is JSON: bounded small, before it is read or parsed.
    max_json_bytes: int = Field(default=1 << 20, gt=0)
    # Browsers from other origins are refused unless listed here.
    cors_origins: list[str] = Field(default_factory=list)
    lease_seconds: float = Field(default=60.0, gt=0, description="training-job lease")
    backoff_seconds: float = Field(default=10.0, ge=0, description="first retry delay")
    backoff_max_seconds: float = Field(default=900.0, ge=0)
    # How long a 3D view login the console asks for opens the view's actions to a new
    # connection (one already open stays so until it closes).
    view_token_seconds: float = Field(default=300.0, gt=0)
    sse_queue_size: int = Field(default=256, gt=0, description="events buffered per client")
    # The robots' state reports are kept in memory and written this often (server.live);
    # a command poll that finds no command committed through this process reads the
    # database at most this often (commands committed through another server process).
    live_flush_seconds: float = Field(default=1.0, gt=0)
    command_recheck_seconds: float = Field(default=1.0, ge=0)
    # Several server processes on one PostgreSQL: each sends its live events to the
    # others and delivers theirs to its own viewers (server.relay, LISTEN/NOTIFY).
    relay_events: bool = False
    # Failed logins: an address that presents this many unknown tokens within the window
    # gets 429 for tokens it has not already used successfully (server/ratelimit.py).
    login_max_failures: int = Field(default=20, ge=1)
    login_window_seconds: float = Field(default=60.0, gt=0)
    # Valid tokens are remembered this long (server.auth.TokenCache): one revoked through
    # this server is refused at once, one revoked through another server process (or in the
    # database itself) within this many seconds. 0: every request looks its token up.
    token_cache_seconds: float = Field(default=5.0, ge=0)
    # The lab's own training presets (a TOML file, contract.training_presets), offered
    # beside the built-in ones.
    training_presets: Path | None = None
    _presets: dict[str, Preset] = PrivateAttr(default_factory=dict)
    dev_mode: bool = Field(default=False, description="echo SQL and log at debug level")
    # Sync routes run on a thread pool. A request's dependencies, route and teardown each
    # take a turn on it, so the pool must stay larger than the requests admitted at once,
    # or a request holding a database connection (or SQLite's write lock) waits for a
    # thread that requests waiting for that very lock occupy. Beyond max_concurrency the
    # server answers 503 (the clients retry).
    worker_threads: int = Field(default=256, ge=8)
    max_concurrency: int = Field(default=192, ge=1)

    @model_validator(mode="after")
    def _relay_needs_postgresql(self) -> Settings:
        if self.relay_events and not self.sqlalchemy_url.startswith("postgresql"):
            raise ValueError("relay_events needs PostgreSQL (its LISTEN/NOTIFY): server "
                             "processes sharing a SQLite file cannot hear each other")
        return self

    @model_validator(mode="after")
    def _tls_files_together(self) -> Settings:
        if (self.tls_certfile is None) != (self.tls_keyfile is None):
            raise ValueError("TLS needs both a certificate and its key (tls_certfile, "
                             "tls_keyfile)")
        for file in (self.tls_certfile, self.tls_keyfile):
            if file is not None and not Path(file).is_file():
                raise ValueError(f"TLS file {file} does not exist")
        return self

    @model_validator(mode="after")
    def _load_presets(self) -> Settings:
        try:
            self._presets = load_presets(self.training_presets)
        except PresetError as exc:
            raise ValueError(str(exc)) from exc
        return self

    @property
    def presets(self) -> dict[str, Preset]:
        """The training presets a session may choose, by name."""
        return self._presets

    @property
    def tls(self) -> bool:
        return self.tls_certfile is not None

    @model_validator(mode="after")
    def _pool_exceeds_concurrency(self) -> Settings:
        if self.max_concurrency >= self.worker_threads:
            raise ValueError(f"max_concurrency ({self.max_concurrency}) must be below "
                             f"worker_threads ({self.worker_threads})")
        return self

    @property
    def sqlalchemy_url(self) -> str:
        url = self.database_url or f"sqlite:///{self.data_dir / 'robocopilot.db'}"
        # psycopg 3 is the driver we ship; plain postgresql:// would pick psycopg2.
        if url.startswith(("postgresql://", "postgres://")):
            url = "postgresql+psycopg://" + url.split("://", 1)[1]
        return url

    def redacted_url(self) -> str:
        """The database URL as it may be printed: without its password."""
        from sqlalchemy.engine import make_url

        return make_url(self.sqlalchemy_url).render_as_string(hide_password=True)

    @property
    def artifacts_dir(self) -> Path:
        return self.data_dir / "artifacts"
