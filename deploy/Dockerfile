# One image for every role of hexgait: `learner`, `actor`, `tfm-worker`, `serve` and the rest of
# the CLI are its commands (ENTRYPOINT ["hexgait"]). Built from the repository root:
#
#   docker build -f deploy/Dockerfile -t hexgait:latest .
#       compiles in a Rust image (stage `compiled`: libtorch from PyPI, cargo build --locked)
#   deploy/collect.sh target/release/hexgait target/image &&
#   podman build -f deploy/Dockerfile --build-arg BINARY=prebuilt -t hexgait:latest .
#       takes a binary built on this machine (stage `prebuilt`), as deploy/smoke.sh does where no
#       registry can be pulled from (BASE_IMAGE is then a locally made Debian bookworm)
#
# The last stage holds the two stripped binaries (hexgait, which runs the commands that need no
# libtorch and hands the rest to hexgait-full beside it), the libtorch libraries hexgait-full links (libtorch_cpu,
# libc10, libgomp and the two small CUDA runtime libraries the PyPI build names), the default
# policy (policies/default) and nothing else; it runs as the non-root user hexgait (10001).
# Size: deploy/README.md.
ARG RUST_IMAGE=docker.io/library/rust:1.95-bookworm
ARG BASE_IMAGE=docker.io/library/debian:bookworm-slim
ARG BINARY=compiled

FROM ${RUST_IMAGE} AS compiled
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3-venv python3-pip binutils \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN ./scripts/libtorch.sh \
 && cargo build --release --locked --bin hexgait --bin hexgait-full \
 && deploy/collect.sh target/release/hexgait /out

FROM ${BASE_IMAGE} AS prebuilt
COPY target/image/ /out/

FROM ${BINARY} AS binary

FROM ${BASE_IMAGE}
RUN groupadd --gid 10001 hexgait \
 && useradd --uid 10001 --gid 10001 --home-dir /data --create-home --shell /usr/sbin/nologin hexgait
COPY --from=binary /out/bin/ /usr/local/bin/
COPY --from=binary /out/lib/ /usr/local/lib/hexgait/
ENV LD_LIBRARY_PATH=/usr/local/lib/hexgait
# The committed general policy (policies/default: `hexgait export`), what `hexgait serve` and
# `hexgait plan` use when no --checkpoint is given.
COPY policies/default/ /usr/local/share/hexgait/policy/
ENV HEXGAIT_POLICY=/usr/local/share/hexgait/policy
# glibc's allocator keeps freed tensor memory (fewer page faults per update; docs/decisions.md).
ENV MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=268435456
USER 10001:10001
WORKDIR /data
EXPOSE 50051
ENTRYPOINT ["hexgait"]
CMD ["--help"]
