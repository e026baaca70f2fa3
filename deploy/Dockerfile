# The `ts2c` binary in a slim image; every role of a run uses it.
# Build from the repository root:  docker build -f deploy/Dockerfile -t ts2c .
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked -p ts2c && cp target/release/ts2c /usr/local/bin/ts2c

FROM debian:bookworm-slim
COPY --from=build /usr/local/bin/ts2c /usr/local/bin/ts2c
COPY deploy/configs /etc/ts2c/configs
WORKDIR /data
# Run directories (metrics, plots, checkpoints, report) land in /data/runs.
VOLUME ["/data"]
ENTRYPOINT ["ts2c"]
CMD ["train", "--config", "/etc/ts2c/configs/driving-ts2c.toml"]
