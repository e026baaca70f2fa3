# A run as three containers: learner (replay, SAC, recorder), arbiter
# (teacher, Q-ensemble, rule) and one simulator worker, joined over zenoh with
# explicit TCP endpoints (no multicast scouting). `cd deploy && docker compose up`.
# Inside the compose network the roles listen on 0.0.0.0; only the gRPC ports
# are published, and only on the host's loopback. Run directory: ./runs.
# Another config: TS2C_CONFIG=/etc/ts2c/configs/pendulum-ts2c.toml docker compose up
# More workers: set `workers = N` in the config and add services with --index 1..N-1.
x-ts2c: &ts2c
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  image: ts2c
  volumes:
    - ./runs:/data/runs
  environment:
    RUST_LOG: info,zenoh=warn
  stop_signal: SIGTERM
  stop_grace_period: 60s

services:
  learner:
    <<: *ts2c
    command: >-
      learner --config ${TS2C_CONFIG:-/etc/ts2c/configs/driving-ts2c.toml}
      --listen tcp/0.0.0.0:7447 --grpc 0.0.0.0:50052
    ports:
      - "127.0.0.1:50052:50052"
    restart: on-failure

  arbiter:
    <<: *ts2c
    command: >-
      arbiter --config ${TS2C_CONFIG:-/etc/ts2c/configs/driving-ts2c.toml}
      --listen tcp/0.0.0.0:7448 --connect tcp/learner:7447 --grpc 0.0.0.0:50051
    ports:
      - "127.0.0.1:50051:50051"
    depends_on: [learner]

  worker:
    <<: *ts2c
    command: >-
      worker --config ${TS2C_CONFIG:-/etc/ts2c/configs/driving-ts2c.toml} --index 0
      --connect tcp/learner:7447 --connect tcp/arbiter:7448
    depends_on: [learner, arbiter]
    restart: on-failure
