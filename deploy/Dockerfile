# The `ts2c` binary, alone in an image built `FROM scratch`: nothing is pulled,
# so the image builds on machines without registry access and, unchanged, on
# any other. Its context is the folder `deploy/stage` fills (the binary, the
# shared libraries it links, the configs and the teachers):
#   deploy/stage && docker build -t ts2c deploy/image
# The layout inside mirrors the repository: `deploy/configs/...` and
# `teachers/...` resolve from the working directory /ts2c, and run directories
# land in /ts2c/runs (a volume).
FROM scratch
COPY root/ /
WORKDIR /ts2c
VOLUME ["/ts2c/runs"]
ENTRYPOINT ["/usr/local/bin/ts2c"]
CMD ["train", "--config", "deploy/configs/pendulum-ts2c.toml"]
