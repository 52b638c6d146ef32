# Override: TLS between the roles of deploy/compose.yaml, the certificates from files on the host.
#
#   HEXGAIT_TLS_DIR holds tls.crt (the learner's certificate chain, naming `learner`, the
#   actors' address for it; add `127.0.0.1` or `localhost` to reach it from this machine),
#   tls.key (its private key) and ca.crt (the CA that signed it, or tls.crt itself when it is
#   self-signed). The container user (10001) must be able to read them. A self-signed
#   certificate must not be marked as a CA (rustls refuses it as the server's own:
#   CaUsedAsEndEntity), which `openssl req -x509` does by default; e.g.
#     openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 365 \
#       -subj /CN=learner -addext subjectAltName=DNS:learner,DNS:localhost,IP:127.0.0.1 \
#       -addext basicConstraints=critical,CA:FALSE -keyout tls.key -out tls.crt && cp tls.crt ca.crt
#
#   export HEXGAIT_TLS_DIR=$PWD/tls
#   docker compose -f deploy/compose.yaml -f deploy/compose.tls.yaml up -d
#   hexgait status --server 127.0.0.1:50051 --tls-ca tls/ca.crt --tls-domain learner
#
# With podman on the host's network, add deploy/compose.host.yaml as well (the actors then reach
# the learner at 127.0.0.1: set HEXGAIT_TLS_NAME to a name the certificate carries, e.g.
# HEXGAIT_TLS_NAME=localhost).
x-tls-volume: &tls-volume "${HEXGAIT_TLS_DIR:?set HEXGAIT_TLS_DIR to the folder holding tls.crt, tls.key and ca.crt}:/tls:ro"

services:
  learner:
    environment:
      HEXGAIT_TLS_SERVER_ARGS: --tls-cert /tls/tls.crt --tls-key /tls/tls.key
      HEXGAIT_TLS_CLIENT_ARGS: --tls-ca /tls/ca.crt --tls-domain ${HEXGAIT_TLS_NAME:-learner}
    volumes:
      - *tls-volume
  actor:
    environment:
      HEXGAIT_TLS_CLIENT_ARGS: --tls-ca /tls/ca.crt --tls-domain ${HEXGAIT_TLS_NAME:-learner}
    volumes:
      - *tls-volume
