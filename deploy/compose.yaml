# A run as containers: a zenoh router, the learner (replay, SAC, recorder), the
# arbiter (teacher, Q-ensemble, rule) and simulator workers, each role
# dialing the router by name (no multicast scouting) on the compose network.
# Only the gRPC ports are published, and only on the host's loopback.
#   deploy/stage && cd deploy && docker compose up      # (docker-compose up with Compose v1)
# deploy/stage fills the image's build context (deploy/image); nothing is pulled.
# Another run:  TS2C_CONFIG=deploy/configs/driving-ts2c.toml docker compose up
# Overrides:    TS2C_SET="--set total_steps=5000 --set name=short" docker compose up
# N workers:    TS2C_SET="--set workers=4" docker compose up --scale worker=4
#               (each replica asks the learner for a free slot, `--index auto`;
#               replicas beyond `workers` wait as spares for a slot to free up)
# Run directories land in ./runs (TS2C_RUNS for another folder; a config placed
# there is seen by the roles as runs/<file>). The roles resume from their
# checkpoints when restarted, so `docker compose restart learner` continues.
x-ts2c: &ts2c
  build: ${TS2C_IMAGE_DIR:-./image}
  image: ${TS2C_IMAGE:-ts2c}
  volumes:
    - ${TS2C_RUNS:-./runs}:/ts2c/runs
  environment:
    RUST_LOG: info,zenoh=warn
  stop_signal: SIGTERM
  stop_grace_period: 60s

services:
  # Every role dials the router only (`--router`), as roles on several hosts would.
  router:
    <<: *ts2c
    command: router --listen tcp/0.0.0.0:7447
    restart: on-failure

  learner:
    <<: *ts2c
    command: >-
      learner --config ${TS2C_CONFIG:-deploy/configs/pendulum-ts2c.toml} ${TS2C_SET:-}
      --router tcp/router:7447 --grpc 0.0.0.0:50052
    ports:
      - "127.0.0.1:${TS2C_LEARNER_PORT:-50052}:50052"
    depends_on: [router]
    restart: on-failure

  arbiter:
    <<: *ts2c
    command: >-
      arbiter --config ${TS2C_CONFIG:-deploy/configs/pendulum-ts2c.toml} ${TS2C_SET:-}
      --router tcp/router:7447 --grpc 0.0.0.0:50051
    ports:
      - "127.0.0.1:${TS2C_ARBITER_PORT:-50051}:50051"
    depends_on: [router, learner]
    restart: on-failure

  worker:
    <<: *ts2c
    command: >-
      worker --config ${TS2C_CONFIG:-deploy/configs/pendulum-ts2c.toml} ${TS2C_SET:-} --index auto
      --router tcp/router:7447
    depends_on: [router, learner, arbiter]
    restart: on-failure
