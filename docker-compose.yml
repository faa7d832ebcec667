# PostgreSQL 16 and two gmmbo replicas sharing it, on ports 8001 and 8002.
#
#   export GMMBO_API_KEYS="$(python -c 'import secrets; print(secrets.token_urlsafe(32))')"
#   docker compose up --build
#   curl http://localhost:8001/healthz
#
# GMMBO_API_KEYS is required (one key or a comma-separated list, each 16+ characters): the
# replicas run with GMMBO_ENVIRONMENT=production, which refuses to start without keys.
# Clients send `Authorization: Bearer KEY`; a study belongs to the key that created it, and
# both replicas see it. Put a load balancer in front of 8001/8002 if clients should see one
# address. The database password below is a placeholder: change it (both places) outside
# a local test.

x-gmmbo: &gmmbo
  build: .
  image: gmmbo:0.1.0
  environment:
    GMMBO_DATABASE_URL: postgresql://gmmbo:gmmbo@db:5432/gmmbo
    GMMBO_API_KEYS: ${GMMBO_API_KEYS:?set GMMBO_API_KEYS to one or more keys of 16+ characters}
    GMMBO_ENVIRONMENT: production
    GMMBO_LOG_LEVEL: ${GMMBO_LOG_LEVEL:-info}
  depends_on:
    db:
      condition: service_healthy
  restart: unless-stopped
  # uvicorn finishes in-flight requests for up to 30 s after SIGTERM.
  stop_grace_period: 35s

services:
  db:
    image: postgres:16
    environment:
      POSTGRES_USER: gmmbo
      POSTGRES_PASSWORD: gmmbo
      POSTGRES_DB: gmmbo
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U gmmbo -d gmmbo"]
      interval: 5s
      timeout: 3s
      retries: 10
      start_period: 10s
    restart: unless-stopped

  gmmbo-1:
    <<: *gmmbo
    ports:
      - "8001:8000"

  gmmbo-2:
    <<: *gmmbo
    ports:
      - "8002:8000"

volumes:
  pgdata:
