# Prefect 3 deployments of agloc. From the repository root:
#   agloc serve                                   # local server (SQLite) + process worker, or the compose stack
#   prefect deploy --prefect-file deployments/prefect.yaml --all
# Work pools: `agloc-process` (type process) runs flows on the worker's machine. Variants:
#   docker:      prefect work-pool create agloc-docker --type docker, job image from docker/Dockerfile
#                (work_pool: {name: agloc-docker, job_variables: {image: agloc-worker:latest}})
#   kubernetes:  prefect work-pool create agloc-k8s --type kubernetes (pip install prefect-kubernetes),
#                same image, job_variables: {image: ..., namespace: agloc, cpu_request: "2", memory_request: 8Gi}
# Credentials never appear here: S3 access comes from the AWS credential chain of the worker
# (environment, ~/.aws, instance role) or a Prefect Secret block read by the worker's environment.
name: agloc
prefect-version: 3.9.4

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
  data: &data
    work_root: /var/lib/agloc/work
    release_dir: /var/lib/agloc/releases/nightly

deployments:
  - name: synthetic-nightly
    description: Synthetic city end to end, every night; its accuracy against the truth is the health check.
    entrypoint: flows/build.py:build_city
    parameters:
      city_file: cities/synthetic.yaml
      truth_dir: data/synthetic/truth
      <<: *data
    work_pool: *process_pool
    schedules:
      - cron: "0 2 * * *"
        timezone: UTC

  - name: hongkong-weekly
    description: UrbanNav Hong Kong (Medium, Deep, Harsh) against the Lands Department 2020 ALS.
    entrypoint: flows/build.py:build_city
    parameters:
      city_file: cities/hongkong.yaml
      <<: *data
    work_pool: *process_pool
    schedules:
      - cron: "0 3 * * 0"
        timezone: UTC

  - name: sanfrancisco-weekly
    description: UrbanLoco San Francisco against USGS 3DEP CA San Francisco B23.
    entrypoint: flows/build.py:build_city
    parameters:
      city_file: cities/sanfrancisco.yaml
      <<: *data
    work_pool: *process_pool
    schedules:
      - cron: "0 3 * * 1"
        timezone: UTC

  - name: wuhan-weekly
    description: WHU-Helmet loops in Hankou against the private 2024 ALS.
    entrypoint: flows/build.py:build_city
    parameters:
      city_file: cities/wuhan.yaml
      <<: *data
    work_pool: *process_pool
    schedules:
      - cron: "0 3 * * 2"
        timezone: UTC

  - name: full-release
    description: All cities into one versioned, verified release, published to S3. Run by hand with a new version.
    entrypoint: flows/build.py:build_release
    parameters:
      city_files: [cities/hongkong.yaml, cities/sanfrancisco.yaml, cities/wuhan.yaml]
      version: 0.1.0
      out_root: /var/lib/agloc/releases
      work_root: /var/lib/agloc/work
      publish_to: s3://agloc-releases/releases
    work_pool: *process_pool
