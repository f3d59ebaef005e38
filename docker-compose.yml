# Distributed mode: PostgreSQL, Redis, the API (orchestrator + /policy), N workers, Flower.
#   docker compose up -d --scale worker=4
#   curl -X POST localhost:8000/studies -H 'content-type: application/json' --data-binary @spec.json
x-ctx-env: &ctx-env
  CTX_DATABASE_URL: postgresql+psycopg://ctx:ctx@postgres:5432/ctx
  CTX_BROKER_URL: redis://redis:6379/0
  CTX_RESULT_BACKEND: redis://redis:6379/1

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: ctx
      POSTGRES_PASSWORD: ctx
      POSTGRES_DB: ctx
    volumes: [pgdata:/var/lib/postgresql/data]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U ctx -d ctx"]
      interval: 5s
      timeout: 3s
      retries: 20

  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]
    volumes: [redisdata:/data]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20

  migrate:
    build: .
    environment: *ctx-env
    command: ["ctx", "db", "upgrade"]
    depends_on:
      postgres: {condition: service_healthy}
    restart: "no"

  api:
    build: .
    environment:
      <<: *ctx-env
      CTX_API_TOKEN: ${CTX_API_TOKEN:-}
      CTX_POLICY_TOKEN: ${CTX_POLICY_TOKEN:-}
      CTX_OBJECTIVE_MODULES: ${CTX_OBJECTIVE_MODULES:-}
    command: ["ctx", "serve", "--host", "0.0.0.0", "--port", "8000"]
    ports: ["127.0.0.1:8000:8000"]
    depends_on:
      migrate: {condition: service_completed_successfully}
      redis: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=3)"]
      interval: 10s
      timeout: 5s
      start_period: 30s
      retries: 6

  worker:
    build: .
    environment:
      CTX_BROKER_URL: redis://redis:6379/0
      CTX_RESULT_BACKEND: redis://redis:6379/1
      CTX_OBJECTIVE_MODULES: ${CTX_OBJECTIVE_MODULES:-}   # re-checked before any import
    # stateless: broker only, no database; scale with --scale worker=N
    command: ["sh", "-c", "exec ctx worker -c $${CTX_WORKER_CONCURRENCY:-2} -n worker-$$(hostname)@%h"]
    depends_on:
      redis: {condition: service_healthy}
    healthcheck:
      test: ["CMD-SHELL", "celery -A services.worker.celery_app inspect ping -d worker-$$(hostname)@$$(hostname) --timeout 5"]
      interval: 30s
      timeout: 10s
      start_period: 30s
      retries: 3

  flower:
    image: mher/flower:2.0
    environment:
      CELERY_BROKER_URL: redis://redis:6379/0
      CELERY_RESULT_BACKEND: redis://redis:6379/1
    command: ["celery", "flower", "--port=5555"]
    ports: ["127.0.0.1:5555:5555"]
    depends_on:
      redis: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:5555/healthcheck', timeout=3)"]
      interval: 15s
      timeout: 5s
      retries: 5

volumes:
  pgdata:
  redisdata:
