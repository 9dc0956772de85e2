# boneset with PostgreSQL on one host: `docker compose -f deploy/compose.yaml up --build`.
#
# Two stateless boneset replicas share one PostgreSQL (cases, uploads, jobs and results all
# live in the database); scale with `--scale boneset=3` (host ports 8080-8082). Set the API
# key hashes first, e.g. in deploy/.env (never commit real ones):
#
#   BONESET_API_KEYS=radiology:<64 hex digits: printf %s "$KEY" | sha256sum>
#   POSTGRES_PASSWORD=<a long random password>
name: boneset

services:
  postgres:
    image: postgres:16-bookworm
    environment:
      POSTGRES_USER: boneset
      POSTGRES_DB: boneset
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD (deploy/.env)}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U boneset -d boneset"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped
    # Not published: only boneset talks to it.

  boneset:
    build:
      context: ..
      dockerfile: Dockerfile
    image: boneset:local
    depends_on:
      postgres:
        condition: service_healthy
    environment:
      BONESET_MODE: production
      BONESET_LISTEN: 0.0.0.0:8080
      BONESET_DATABASE_URL: postgres://boneset:${POSTGRES_PASSWORD}@postgres:5432/boneset
      BONESET_DATABASE_MAX_CONNECTIONS: "10"
      BONESET_API_KEYS: ${BONESET_API_KEYS:?set BONESET_API_KEYS (deploy/.env)}
      BONESET_CORS_ORIGINS: ${BONESET_CORS_ORIGINS:-}
      BONESET_CONCURRENT_JOBS: "1"
      BONESET_ENGINE_THREADS: "2"
      BONESET_RETENTION_HOURS: "72"
      BONESET_LOG: info
    deploy:
      replicas: 2
      resources:
        limits:
          cpus: "2"
          memory: 4g
    ports:
      # Loopback only: put a TLS-terminating proxy in front for other hosts.
      - "127.0.0.1:8080-8082:8080"
    read_only: true
    tmpfs:
      - /tmp
    cap_drop: [ALL]
    security_opt:
      - no-new-privileges:true
    # SIGTERM (via tini) drains: stop claiming, finish or hand back running jobs.
    stop_grace_period: 60s
    restart: unless-stopped

volumes:
  pgdata:
