# A real deployment: Postgres, MinIO (S3-compatible blob store), the server, and any
# number of workers:   docker compose up --build --scale worker=4
# The binaries read the same variables as on a single machine (see README).
#
# No credential is written here: each comes from the environment (or an `.env` file
# beside this one, kept out of version control), and compose refuses to start without
# them, e.g.
#   POSTGRES_PASSWORD=$(openssl rand -hex 24) MINIO_ROOT_USER=squatwatch \
#   MINIO_ROOT_PASSWORD=$(openssl rand -hex 24) docker compose up --build
# Only the server is published, on 127.0.0.1: put the TLS proxy in front of it
# (docs/access.md) and run the server with SQUATWATCH_TRUST_PROXY=true behind it.
# The first admin token, printed once:
#   docker compose run --rm server token create --role admin --label "first admin"
x-squatwatch-env: &squatwatch-env
  DATABASE_URL: postgres://squatwatch:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@postgres:5432/squatwatch
  S3_BUCKET: squatwatch
  S3_ENDPOINT: http://minio:9000
  S3_REGION: us-east-1
  S3_ALLOW_HTTP: "true"
  AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER:?set MINIO_ROOT_USER}
  AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD}
  SQUATWATCH_LOG: info,sqlx=warn
  SQUATWATCH_LOG_FORMAT: json

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: squatwatch
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
      POSTGRES_DB: squatwatch
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U squatwatch -d squatwatch"]
      interval: 5s
      timeout: 3s
      retries: 20

  minio:
    image: minio/minio:latest
    command: server /data --console-address ":9001"
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:?set MINIO_ROOT_USER}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD}
    volumes:
      - blobs:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 3s
      retries: 20

  # Creates the bucket once MinIO is up.
  minio-init:
    image: minio/mc:latest
    depends_on:
      minio:
        condition: service_healthy
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:?set MINIO_ROOT_USER}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD}
    # $$: the container's shell, not compose, expands these.
    entrypoint: >
      /bin/sh -c "mc alias set local http://minio:9000 \"$$MINIO_ROOT_USER\" \"$$MINIO_ROOT_PASSWORD\" &&
                  mc mb --ignore-existing local/squatwatch"
    restart: "no"

  server:
    build: .
    command: ["serve"]
    environment:
      <<: *squatwatch-env
      SQUATWATCH_BIND: 0.0.0.0:8080
    ports:
      - "127.0.0.1:8080:8080"
    depends_on:
      postgres:
        condition: service_healthy
      minio-init:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8080/readyz"]
      interval: 10s
      timeout: 5s
      retries: 10
    restart: unless-stopped

  worker:
    build: .
    command: ["work"]
    environment:
      <<: *squatwatch-env
      SQUATWATCH_WORKER_CONCURRENCY: "4"
    depends_on:
      postgres:
        condition: service_healthy
      minio-init:
        condition: service_completed_successfully
      server:
        condition: service_healthy
    # SIGTERM lets running jobs finish or hands their leases back.
    stop_grace_period: 30s
    restart: unless-stopped

volumes:
  pgdata:
  blobs:
