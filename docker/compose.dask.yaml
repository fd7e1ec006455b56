# A Dask cluster for 'swarmslam experiment': one scheduler, workers of one thread each, and the
# experiment itself as a client that submits its runs to them.
#   docker compose -f docker/compose.dask.yaml up --build --scale dask-worker=4 --abort-on-container-exit experiment
# Results land in ./results on the host. Workers need no data: each task carries its world's content;
# only the experiment service reads Bailey's map, from the data folder mounted at /data.
# From another machine, point 'swarmslam experiment --scheduler tcp://HOST:8786' at the scheduler.
x-swarmslam: &swarmslam
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: swarmslam:latest

services:
  dask-scheduler:
    <<: *swarmslam
    entrypoint: ["dask", "scheduler"]
    command: ["--port", "8786", "--dashboard-address", ":8787"]
    environment:
      # one run per worker, so a worker's death counts against that run alone; a run that killed
      # three workers is recorded as failed (the same rules as the local cluster's)
      DASK_DISTRIBUTED__SCHEDULER__WORKER_SATURATION: "1.0"
      DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES: "2"
    ports: ["127.0.0.1:8786:8786", "127.0.0.1:8787:8787"]

  dask-worker:
    <<: *swarmslam
    entrypoint: ["dask", "worker"]
    command: ["tcp://dask-scheduler:8786", "--nthreads", "1", "--nworkers", "1", "--no-dashboard"]
    depends_on: [dask-scheduler]
    deploy:
      replicas: 2

  experiment:
    <<: *swarmslam
    depends_on: [dask-scheduler, dask-worker]
    command: ["experiment", "--preset", "quick", "--scheduler", "tcp://dask-scheduler:8786", "--out", "/results/quick", "--quiet"]
    environment:
      SWARMSLAM_DATA: /data
    volumes: ["${SWARMSLAM_DATA:-../../shared/data}:/data:ro", "../results:/results"]
    user: root
