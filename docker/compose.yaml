# agloc production-like stack: Prefect server on PostgreSQL, an S3-compatible object store (MinIO),
# a worker, and optionally a Dask scheduler with workers (profile "dask").
#   cp docker/env.example docker/.env   # then set real secrets; docker/.env is never committed
#   docker compose -f docker/compose.yaml --env-file docker/.env up -d
# Prefect server auth: PREFECT_SERVER_API_AUTH_STRING ("user:password") protects the API and UI; clients
# (the worker, agloc build) send the same value as PREFECT_API_AUTH_STRING.
name: agloc

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: prefect
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in docker/.env}
      POSTGRES_DB: prefect
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U prefect"]
      interval: 5s
      retries: 10

  prefect-server:
    image: prefecthq/prefect:3.9.4-python3.11
    command: prefect server start --host 0.0.0.0
    environment:
      PREFECT_API_DATABASE_CONNECTION_URL: postgresql+asyncpg://prefect:${POSTGRES_PASSWORD}@postgres:5432/prefect
      PREFECT_SERVER_API_AUTH_STRING: ${PREFECT_SERVER_API_AUTH_STRING:?set it in docker/.env}
    ports:
      - "127.0.0.1:4200:4200"
    depends_on:
      postgres:
        condition: service_healthy

  minio:
    image: minio/minio:latest
    command: server /data --console-address ":9001"
    env_file: .env
    ports:
      - "127.0.0.1:9000:9000"
      - "127.0.0.1:9001:9001"
    volumes:
      - objects:/data

  worker:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: agloc-worker:latest
    env_file: .env
    environment:
      PREFECT_API_URL: http://prefect-server:4200/api
      PREFECT_API_AUTH_STRING: ${PREFECT_SERVER_API_AUTH_STRING}
      AWS_ENDPOINT_URL_S3: http://minio:9000
    volumes:
      - agloc-data:/var/lib/agloc
      - ../cities:/opt/agloc/cities:ro
    depends_on:
      - prefect-server
      - minio

  dask-scheduler:
    image: agloc-worker:latest
    profiles: ["dask"]
    command: dask scheduler
    ports:
      - "127.0.0.1:8786:8786"
      - "127.0.0.1:8787:8787"

  dask-worker:
    image: agloc-worker:latest
    profiles: ["dask"]
    command: dask worker tcp://dask-scheduler:8786 --nthreads 1
    deploy:
      replicas: 2
    volumes:
      - agloc-data:/var/lib/agloc
    depends_on:
      - dask-scheduler

volumes:
  pgdata:
  objects:
  agloc-data:
