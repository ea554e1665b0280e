# Postgres, the PIKE server and three simulated AIKE agents exploring the built-in office.
#   PIKE_OPERATOR_KEY=... PIKE_FLEET_KEY=... docker compose up --build
# then http://127.0.0.1:8000/docs and `pike --url http://127.0.0.1:8000 agents`.
# Each agent simulates its own robot (separate processes do not share one simulated world;
# `pike demo` runs agents that see each other).
x-agent: &agent
  build: .
  depends_on:
    server:
      condition: service_healthy
  environment:
    PIKE_FLEET_KEY: ${PIKE_FLEET_KEY:?set PIKE_FLEET_KEY (32+ characters)}
  restart: on-failure

services:
  db:
    image: postgres:15
    environment:
      POSTGRES_USER: pike
      POSTGRES_PASSWORD: pike
      POSTGRES_DB: pike
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U pike"]
      interval: 2s
      retries: 30

  server:
    build: .
    depends_on:
      db:
        condition: service_healthy
    environment:
      PIKE_DATABASE_URL: postgresql+psycopg://pike:pike@db:5432/pike
      PIKE_OPERATOR_KEY: ${PIKE_OPERATOR_KEY:?set PIKE_OPERATOR_KEY (32+ characters)}
      PIKE_FLEET_KEY: ${PIKE_FLEET_KEY:?set PIKE_FLEET_KEY (32+ characters)}
    ports:
      - "127.0.0.1:8000:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"]
      interval: 2s
      retries: 30

  agent-1:
    <<: *agent
    command: ["aike", "run", "--server", "http://server:8000", "--name", "aike-1",
              "--robot", "sim:office@2.0,0.8", "--start-pose=0,0", "--mode", "explore",
              "--speed", "20"]
  agent-2:
    <<: *agent
    command: ["aike", "run", "--server", "http://server:8000", "--name", "aike-2",
              "--robot", "sim:office@1.43,0.62", "--start-pose=-0.57,-0.18", "--mode",
              "explore", "--speed", "20"]
  agent-3:
    <<: *agent
    command: ["aike", "run", "--server", "http://server:8000", "--name", "aike-3",
              "--robot", "sim:office@1.18,1.17", "--start-pose=-0.82,0.37", "--mode",
              "explore", "--speed", "20"]

volumes:
  pgdata:
