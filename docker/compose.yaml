# The studio deployment on one host: docker compose -f docker/compose.yaml up
# (see docker/README.md). STBN_TOKENS and REDIS_PASSWORD must be set (e.g. in docker/.env).

x-broker: &broker
  STBN_BROKER: redis://:${REDIS_PASSWORD:?set REDIS_PASSWORD}@redis:6379/0

services:
  redis:
    image: redis:7
    # AOF with an fsync per write: a job the API accepted survives a crash of Redis.
    command: ["sh", "-c", "exec redis-server --appendonly yes --appendfsync always --save '' --requirepass \"$$REDIS_PASSWORD\""]
    environment:
      REDIS_PASSWORD: ${REDIS_PASSWORD:?set REDIS_PASSWORD}
    volumes:
      - redis-data:/data
    ports:
      - "${STBN_REDIS_PORT:-6379}:6379"          # workers on other machines connect here
    healthcheck:
      test: ["CMD-SHELL", "redis-cli -a \"$$REDIS_PASSWORD\" --no-auth-warning ping | grep -q PONG"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: stbn:latest
    command: ["serve", "--host", "0.0.0.0", "--port", "8000", "--cache", "/cache"]
    environment:
      <<: *broker
      STBN_TOKENS: ${STBN_TOKENS:?set STBN_TOKENS (bearer tokens, comma separated)}
    volumes:
      - cache:/cache
    ports:
      - "${STBN_PORT:-8000}:8000"
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 20s
    restart: unless-stopped

  worker:
    build:                   # as the api's: older compose versions would pull stbn:latest
      context: ..
      dockerfile: docker/Dockerfile
    image: stbn:latest
    # Writes to the shared cache volume directly; scale with --scale worker=N.
    command: ["worker", "--cache", "/cache"]
    environment: *broker
    volumes:
      - cache:/cache
    depends_on:
      api:
        condition: service_healthy
    restart: unless-stopped

volumes:
  redis-data:
  cache:
