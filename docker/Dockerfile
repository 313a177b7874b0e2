# Worker image for agloc: the same installation the README's set-up performs.
FROM python:3.11-slim-bookworm

# libusb-1.0-0: open3d links against it; libgomp1: open3d/small_gicp OpenMP runtime.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 make \
 && rm -rf /var/lib/apt/lists/*

ENV AGLOC_HOME=/opt/agloc \
    PYTHONUNBUFFERED=1 \
    PREFECT_LOCAL_STORAGE_PATH=/var/lib/agloc/prefect-results
WORKDIR /opt/agloc
COPY pyproject.toml README.md ./
COPY agloc ./agloc
COPY flows ./flows
COPY tasks ./tasks
COPY cities ./cities
COPY deployments ./deployments
RUN pip install --no-cache-dir ".[dask]"
RUN mkdir -p /var/lib/agloc/work /var/lib/agloc/releases /var/lib/agloc/prefect-results

# A process worker polling the agloc pool; PREFECT_API_URL comes from the environment (compose).
CMD ["prefect", "worker", "start", "--pool", "agloc-process", "--type", "process"]
