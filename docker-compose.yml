# The same stack as `robocopilot up`, with PostgreSQL and one container per process.
# Runs on a Docker engine, or on podman (podman-compose): where no image registry is
# reachable, scripts/images.sh builds every image from Debian's packages, and
# ROBOCOPILOT_POSTGRES_IMAGE=robocopilot-postgres:latest takes its database image.
# Secrets come from the environment or an .env file beside this file:
#   POSTGRES_PASSWORD, ROBOCOPILOT_CONTROL_TOKEN, ROBOCOPILOT_WORKER_TOKEN
# (create the tokens once with `docker-compose run --rm server token create --role ...`).
# More workers, here or on other machines: `docker-compose up --scale worker=3`, or run
# `robocopilot worker --server URL --token TOKEN` anywhere that reaches the server.
version: "3.8"

x-app: &app
  restart: unless-stopped

services:
  db:
    image: ${ROBOCOPILOT_POSTGRES_IMAGE:-postgres:16}
    restart: unless-stopped
    environment:
      POSTGRES_USER: robocopilot
      POSTGRES_DB: robocopilot
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U robocopilot -d robocopilot"]
      interval: 5s
      timeout: 3s
      retries: 20

  server:
    <<: *app
    build: {context: ., args: {ROLE: server}}
    image: robocopilot-server:latest
    # Clear HTTP inside the compose network only (ports are published on 127.0.0.1); a
    # lab network reaches it through a TLS-terminating proxy (README, Deployment).
    # ROBOCOPILOT_SERVER_PROCESSES: worker processes on the one address (their live events
    # relayed through PostgreSQL); a lab's fleet needs more than one (README, Deployment).
    command: ["server", "--host", "0.0.0.0", "--port", "8420", "--no-access-log",
              "--insecure", "--processes", "${ROBOCOPILOT_SERVER_PROCESSES:-1}"]
    environment:
      ROBOCOPILOT_DATABASE_URL: postgresql+psycopg://robocopilot:${POSTGRES_PASSWORD}@db/robocopilot
      ROBOCOPILOT_DATA_DIR: /data
    volumes:
      - artifacts:/data
    ports:
      # The console; loopback unless you publish it on purpose.
      - "127.0.0.1:${ROBOCOPILOT_PORT:-8420}:8420"
    depends_on:
      db:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8420/api/v1/health', timeout=3)"]
      interval: 5s
      timeout: 4s
      retries: 20

  control:
    <<: *app
    build: {context: ., args: {ROLE: control}}
    image: robocopilot-control:latest
    command: ["control", "--task", "pick", "--server", "http://server:8420",
              "--operator", "simulated", "--robot-name", "sim-1", "--out", "/outbox",
              "--viser", "8080", "--viser-host", "0.0.0.0"]
    environment:
      ROBOCOPILOT_CONTROL_TOKEN: ${ROBOCOPILOT_CONTROL_TOKEN:?set ROBOCOPILOT_CONTROL_TOKEN}
    volumes:
      - outbox:/outbox  # recordings wait here while the server is away
    ports:
      - "127.0.0.1:${ROBOCOPILOT_VISER_PORT:-8080}:8080"  # the Viser 3D view
    depends_on:
      server:
        condition: service_healthy

  worker:
    <<: *app
    build: {context: ., args: {ROLE: worker}}
    image: robocopilot-worker:latest
    command: ["worker", "--server", "http://server:8420"]
    environment:
      ROBOCOPILOT_WORKER_TOKEN: ${ROBOCOPILOT_WORKER_TOKEN:?set ROBOCOPILOT_WORKER_TOKEN}
    depends_on:
      server:
        condition: service_healthy

  # A worker on an NVIDIA GPU: `docker-compose --profile gpu up`.
  worker-gpu:
    <<: *app
    build: {context: ., args: {ROLE: worker}}
    image: robocopilot-worker:latest
    profiles: ["gpu"]
    command: ["worker", "--server", "http://server:8420"]
    environment:
      ROBOCOPILOT_WORKER_TOKEN: ${ROBOCOPILOT_WORKER_TOKEN:?set ROBOCOPILOT_WORKER_TOKEN}
    depends_on:
      server:
        condition: service_healthy
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: all
              capabilities: [gpu]

volumes:
  pgdata:
  artifacts:
  outbox:
