# Override for machines where containers can only use the host's network (podman here: no
# bridge network is set up, and nothing may reach other addresses): every role on the host's
# network, every port bound on 127.0.0.1, the ulimits podman needs on these machines
# (docs: ../shared/DESIGN.md). Each actor keeps its own IPC namespace and /tmp.
#
#   podman-compose -f deploy/compose.yaml -f deploy/compose.host.yaml up -d
services:
  learner:
    network_mode: host
    environment:
      HEXGAIT_LISTEN: 127.0.0.1:${HEXGAIT_PORT:-50051}
    ulimits: &ulimits
      nofile: 1024
      nproc: 1024
  actor:
    network_mode: host
    environment:
      HEXGAIT_LEARNER: 127.0.0.1:${HEXGAIT_PORT:-50051}
    ulimits: *ulimits
