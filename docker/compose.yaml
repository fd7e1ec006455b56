# Each service in its own container, joined by the official Zenoh router.
#   docker compose -f docker/compose.yaml up --build --abort-on-container-exit
# The recording lands in ./recordings on the host. Every service must get the same run options.
x-swarmslam: &swarmslam
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: swarmslam:latest
  depends_on: [router]
  environment:
    RUN_OPTS: ""

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports: ["127.0.0.1:7447:7447"]

  recorder:
    <<: *swarmslam
    command: ["record", "--mode", "client", "--connect", "tcp/router:7447", "--run", "docker", "--particles", "100", "--seed", "1", "--out", "/recordings"]
    volumes: ["../recordings:/recordings"]
    user: root

  evaluator:
    <<: *swarmslam
    command: ["evaluator", "--mode", "client", "--connect", "tcp/router:7447", "--run", "docker", "--particles", "100", "--seed", "1"]

  mapper:
    <<: *swarmslam
    command: ["mapper", "--mode", "client", "--connect", "tcp/router:7447", "--run", "docker", "--particles", "100", "--seed", "1"]

  pose-filter:
    <<: *swarmslam
    command: ["pose-filter", "--mode", "client", "--connect", "tcp/router:7447", "--run", "docker", "--particles", "100", "--seed", "1"]

  sim:
    <<: *swarmslam
    depends_on: [router, recorder, evaluator, mapper, pose-filter]
    command: ["sim", "--mode", "client", "--connect", "tcp/router:7447", "--run", "docker", "--particles", "100", "--seed", "1", "--rate", "max"]
