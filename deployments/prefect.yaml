# Prefect 3 deployments of agloc. Register them all, with their schedules, from anywhere:
#   agloc serve                                     # local server (SQLite) + process worker; prints:
#   PREFECT_API_URL=http://127.0.0.1:4200/api agloc deploy [--notify-url https://hooks.example/...]
# `agloc deploy` runs `prefect deploy --all --prefect-file deployments/prefect.yaml` from the repository
# root (entry points are relative to it) and creates the work pool, the tile download concurrency limit
# and, with --notify-url, the alerts: failed runs posted by the flows' failure hook, crashed runs by an automation;
# and the heartbeat watch that sets Crashed a run whose process and worker are gone (no heartbeat for 90 s).
#
# Where flow runs start: the pull step changes into $AGLOC_HOME, filled in when the deployments are
# registered: `agloc deploy` sets it to the repository it runs from. For workers that run the image
# (docker/Dockerfile) register with AGLOC_HOME=/opt/agloc agloc deploy.
# Data paths below are relative to it: data/ (git-ignored; the compose stack mounts a volume there).
# The real cities' schedules start paused: their bags (cities/bags/...) and, for Wuhan, its private ALS
# bucket are not in the repository. Put them where the city file says, then resume the schedule; a run
# without them fails in its first second, naming the missing file.
#
# Work pools: `agloc-process` (type process) runs flows on the worker's machine. Variants:
#   docker:      prefect work-pool create agloc-docker --type docker, job image from docker/Dockerfile
#                (work_pool: {name: agloc-docker, job_variables: {image: agloc-worker:<version>}})
#   kubernetes:  prefect work-pool create agloc-k8s --type kubernetes (pip install prefect-kubernetes),
#                same image, job_variables: {image: ..., namespace: agloc, cpu_request: "2", memory_request: 8Gi}
# Credentials never appear here: S3 access comes from the AWS credential chain of the worker
# (environment, ~/.aws, instance role) or a Prefect Secret block read by the worker's environment.
name: agloc
prefect-version: 3.9.8

build: null
push: null

pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $AGLOC_HOME }}"

definitions:
  work_pools:
    process: &process_pool
      name: agloc-process
      work_queue_name: default
      job_variables:
        env:
          # a heartbeat every 30 s (Prefect's default: 180 s): the automation 'agloc: flow run without
          # heartbeat' sets Crashed a run silent for 90 s, where no worker is left to (flows/operations.py)
          PREFECT_FLOWS_HEARTBEAT_FREQUENCY: "30"

deployments:
  - name: synthetic-nightly
    description: >-
      The synthetic city end to end, every night, against its truth: the pipeline's health check. The city
      is simulated into data/synthetic on the first run and reused after; each night's release lands in
      its own dated folder under data/releases/nightly.
    entrypoint: flows/build.py:build_synthetic
    parameters:
      synthetic_dir: data/synthetic
      length_m: 600
      seed: 0
      out_root: data/releases/nightly
      work_root: data/work
      dated: true
    work_pool: *process_pool
    schedules:
      - cron: "0 2 * * *"
        timezone: UTC

  - name: hongkong-weekly
    description: UrbanNav Hong Kong (Medium, Deep, Harsh) against the Lands Department 2020 ALS.
    entrypoint: flows/build.py:build_city
    parameters:
      city_file: cities/hongkong.yaml
      out_root: data/releases/weekly/hongkong
      work_root: data/work
      dated: true
    work_pool: *process_pool
    schedules:
      - cron: "0 3 * * 0"
        timezone: UTC
        active: false  # activate (UI or `prefect deployment schedule resume`) once its bags and tiles are in place

  - name: sanfrancisco-weekly
    description: UrbanLoco San Francisco against USGS 3DEP CA San Francisco B23.
    entrypoint: flows/build.py:build_city
    parameters:
      city_file: cities/sanfrancisco.yaml
      out_root: data/releases/weekly/sanfrancisco
      work_root: data/work
      dated: true
    work_pool: *process_pool
    schedules:
      - cron: "0 3 * * 1"
        timezone: UTC
        active: false  # activate (UI or `prefect deployment schedule resume`) once its bags and tiles are in place

  - name: wuhan-weekly
    description: WHU-Helmet loops in Hankou against the private 2024 ALS.
    entrypoint: flows/build.py:build_city
    parameters:
      city_file: cities/wuhan.yaml
      out_root: data/releases/weekly/wuhan
      work_root: data/work
      dated: true
    work_pool: *process_pool
    schedules:
      - cron: "0 3 * * 2"
        timezone: UTC
        active: false  # activate (UI or `prefect deployment schedule resume`) once its bags and tiles are in place

  - name: full-release
    description: >-
      All cities into one versioned, verified release, published to S3 (the bucket is created when
      missing). Run by hand with a new version.
    entrypoint: flows/build.py:build_release
    parameters:
      city_files: [cities/hongkong.yaml, cities/sanfrancisco.yaml, cities/wuhan.yaml]
      version: 0.1.0
      out_root: data/releases
      work_root: data/work
      publish_to: s3://agloc-releases/releases
      create_bucket: true
      # sequences built at once (null: all of them with runner dask and a dask_address, else 1 -- on one
      # machine a sequence's stages already fill its cores; docs/scaling.md "Sequences in parallel")
      max_parallel_sequences: null
    work_pool: *process_pool
