# agloc production-like stack: Prefect server on PostgreSQL, an S3-compatible object store (SeaweedFS),
# a one-shot service that creates the release bucket, a worker, and optionally a Dask scheduler with
# workers (profile "dask"). See "Production stack" in README.md.
#   cp docker/env.example docker/.env   # then set real secrets; docker/.env is never committed
#   docker compose -f docker/compose.yaml --env-file docker/.env up -d --build
# Prefect server auth: PREFECT_SERVER_API_AUTH_STRING ("user:password") protects the API and UI; clients
# (the worker, agloc build) send the same value as PREFECT_API_AUTH_STRING. /api/health stays open for
# the healthcheck.
# Every image is pinned to a release; prefecthq/prefect matches the prefect version the worker image
# installs (tests/test_compose.py checks both). Ports bind to 127.0.0.1 only.
name: agloc

# Settings every agloc container (worker, bucket-init, Dask) shares: the Prefect API, the object store.
x-agloc-env: &agloc-env
  PREFECT_API_URL: http://prefect-server:4200/api
  PREFECT_API_AUTH_STRING: ${PREFECT_SERVER_API_AUTH_STRING:?set PREFECT_SERVER_API_AUTH_STRING in docker/.env}
  AWS_ENDPOINT_URL_S3: http://seaweedfs:8333
  AWS_DEFAULT_REGION: us-east-1
  AWS_ACCESS_KEY_ID: ${AWS_ACCESS_KEY_ID:?set AWS_ACCESS_KEY_ID in docker/.env}
  AWS_SECRET_ACCESS_KEY: ${AWS_SECRET_ACCESS_KEY:?set AWS_SECRET_ACCESS_KEY in docker/.env}
  # boto3 >= 1.36 sends CRC checksum trailers by default; S3-compatible stores may reject them. agloc's
  # own client already asks for checksums only when required; this covers every other boto3 client.
  AWS_REQUEST_CHECKSUM_CALCULATION: when_required
  AWS_RESPONSE_CHECKSUM_VALIDATION: when_required
  AGLOC_RELEASE_BUCKET: agloc-releases

services:
  postgres:
    image: postgres:16.13
    restart: unless-stopped
    environment:
      POSTGRES_USER: prefect
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in docker/.env}
      POSTGRES_DB: prefect
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U prefect -d prefect"]
      interval: 5s
      timeout: 5s
      retries: 10
      start_period: 10s

  prefect-server:
    image: prefecthq/prefect:3.9.8-python3.11
    restart: unless-stopped
    command: prefect server start --host 0.0.0.0
    environment:
      PREFECT_API_DATABASE_CONNECTION_URL: postgresql+asyncpg://prefect:${POSTGRES_PASSWORD}@postgres:5432/prefect
      PREFECT_SERVER_API_AUTH_STRING: ${PREFECT_SERVER_API_AUTH_STRING:?set it in docker/.env}
      PREFECT_SERVER_ANALYTICS_ENABLED: "false"
    ports:
      - "127.0.0.1:4200:4200"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:4200/api/health', timeout=5)"]
      interval: 10s
      timeout: 10s
      retries: 12
      start_period: 30s
    depends_on:
      postgres:
        condition: service_healthy

  # SeaweedFS in one process: master, volume server, filer and S3 gateway. The image's entrypoint adds
  # -dir=/data -volume.max=0 (volumes sized to the disk). Its S3 admin identity is the key pair in
  # AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY (used when no s3.json is configured), the same pair the
  # agloc containers use. The image is Alpine with curl; /healthz answers once the S3 gateway listens.
  seaweedfs:
    image: chrislusf/seaweedfs:4.44
    restart: unless-stopped
    command: server -s3 -ip=seaweedfs -ip.bind=0.0.0.0
    environment:
      AWS_ACCESS_KEY_ID: ${AWS_ACCESS_KEY_ID:?set AWS_ACCESS_KEY_ID in docker/.env}
      AWS_SECRET_ACCESS_KEY: ${AWS_SECRET_ACCESS_KEY:?set AWS_SECRET_ACCESS_KEY in docker/.env}
    ports:
      - "127.0.0.1:8333:8333"
    volumes:
      - objects:/data
    healthcheck:
      test: ["CMD", "curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:8333/healthz"]
      interval: 5s
      timeout: 5s
      retries: 12
      start_period: 15s

  # One-shot: creates s3://agloc-releases (idempotent) before the worker starts, so full-release
  # publishing has its bucket. Runs the worker image; exits 0 when the bucket exists (also on reruns).
  bucket-init:
    image: agloc-worker:0.1.0
    restart: "no"
    command: ["python", "docker/ensure_bucket.py"]
    environment:
      <<: *agloc-env
    depends_on:
      seaweedfs:
        condition: service_healthy

  # The worker builds agloc-worker:0.1.0; bucket-init and the Dask services run the same image (compose
  # builds it before starting any of them and does not try to pull it).
  worker:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: agloc-worker:0.1.0
    restart: unless-stopped
    environment:
      <<: *agloc-env
    volumes:
      - agloc-data:/var/lib/agloc
      - ../cities:/opt/agloc/cities:ro
    healthcheck:
      # prefect worker --with-healthcheck (the image's CMD) serves /health on :8080
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/health', timeout=5)"]
      interval: 30s
      timeout: 10s
      retries: 3
      start_period: 60s
    depends_on:
      prefect-server:
        condition: service_healthy
      seaweedfs:
        condition: service_healthy
      bucket-init:
        condition: service_completed_successfully

  dask-scheduler:
    image: agloc-worker:0.1.0
    profiles: ["dask"]
    restart: unless-stopped
    command: dask scheduler
    environment:
      <<: *agloc-env
    ports:
      - "127.0.0.1:8786:8786"
      - "127.0.0.1:8787:8787"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8787/health', timeout=5)"]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 20s

  dask-worker:
    image: agloc-worker:0.1.0
    profiles: ["dask"]
    restart: unless-stopped
    command: dask worker tcp://dask-scheduler:8786 --nthreads 1 --dashboard-address :8790
    environment:
      <<: *agloc-env
    deploy:
      replicas: 2
    volumes:
      # the same work root and city files as the worker, at the same paths: tasks hand each other paths
      - agloc-data:/var/lib/agloc
      - ../cities:/opt/agloc/cities:ro
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8790/health', timeout=5)"]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 20s
    depends_on:
      dask-scheduler:
        condition: service_healthy

volumes:
  pgdata:
  objects:
  agloc-data:
