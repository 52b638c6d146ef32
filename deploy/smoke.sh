#!/usr/bin/env bash
# deploy/smoke.sh: the compose cluster, end to end, in real containers.
#
#   1. builds the image (deploy/Dockerfile) from a binary built here (stage `prebuilt`;
#      SMOKE_BUILD=compiled compiles in a Rust image instead, where one can be pulled);
#   2. starts deploy/compose.yaml (+ deploy/compose.host.yaml with podman, which has only the
#      host's network here) with two actors, each with its own two TFM workers;
#   3. waits until the learner's Status shows transitions from both actors, asks for one plan;
#   4. restarts the actors: the learner goes on (same container, never restarted) and keeps every
#      transition it had acknowledged; both actors deliver again;
#   5. restarts the learner: it resumes from its checkpoint with its replay, the actors go on;
#   6. tears everything down (also on failure), volume included.
#
# SMOKE_TLS=1 runs the same with deploy/compose.tls.yaml: a self-signed certificate made here
# with openssl (names learner, localhost, 127.0.0.1), every client over TLS, and a plain-text
# client must get no Status.
#
# Engine: docker (with `docker compose`) where a Docker engine answers, else podman with
# podman-compose (podman, runc and debootstrap installed with apt when missing and run as root,
# podman-compose 1.5.0 from PyPI into target/smoke/venv). No registry is needed: with
# podman the Debian base image is made here with debootstrap and `podman import`.
# Takes about 6 minutes on the 2-core development machine once the base image exists (+2-3 for
# debootstrap the first time, + the cargo build when target/release/hexgait is missing).
set -euo pipefail
cd "$(dirname "$0")/.."
t_start=$(date +%s)
say() { echo "== smoke [$(($(date +%s) - t_start)) s] $*"; }
fail() {
  echo "smoke: FAILED: $*" >&2
  exit 1
}

work=${SMOKE_WORK:-$PWD/target/smoke}
mkdir -p "$work"
image=${HEXGAIT_IMAGE:-localhost/hexgait:smoke}
export HEXGAIT_IMAGE=$image

# --- the engine -----------------------------------------------------------------------------
if [ -z "${SMOKE_ENGINE:-}" ]; then
  if command -v docker >/dev/null 2>&1 && docker info >/dev/null 2>&1; then
    SMOKE_ENGINE=docker
  else
    SMOKE_ENGINE=podman
  fi
fi
compose_files=(-f deploy/compose.yaml)
case "$SMOKE_ENGINE" in
  docker)
    engine=(docker)
    compose=(docker compose)
    base_image=${BASE_IMAGE:-docker.io/library/debian:bookworm-slim}
    ;;
  podman)
    if ! command -v podman >/dev/null 2>&1 || ! command -v debootstrap >/dev/null 2>&1 \
      || ! command -v runc >/dev/null 2>&1; then
      [ "$(id -u)" = 0 ] || fail "podman, debootstrap and runc are needed (apt-get install them as root)"
      say "installing podman, runc, debootstrap (apt)"
      apt-get update -qq
      DEBIAN_FRONTEND=noninteractive apt-get install -y -qq podman runc debootstrap >/dev/null
    fi
    # podman-compose from PyPI, pinned: Debian bookworm's 1.0.3 puts a service with
    # `network_mode: host` on the project's network as well (podman refuses the container) and
    # ignores --scale.
    if [ ! -x "$work/venv/bin/podman-compose" ]; then
      say "installing podman-compose 1.5.0 (PyPI) into $work/venv"
      python3 -m venv "$work/venv"
      "$work/venv/bin/pip" install --quiet --disable-pip-version-check "podman-compose==1.5.0"
    fi
    # runc, not crun, on these machines (../shared/DESIGN.md); host networking only.
    cat >"$work/containers.conf" <<'EOF'
[engine]
runtime = "runc"
events_logger = "file"
cgroup_manager = "cgroupfs"
[containers]
netns = "host"
default_ulimits = ["nofile=1024:1024", "nproc=1024:1024"]
EOF
    export CONTAINERS_CONF=$work/containers.conf
    engine=(podman)
    compose=("$work/venv/bin/podman-compose")
    compose_files+=(-f deploy/compose.host.yaml)
    base_image=${BASE_IMAGE:-localhost/debian:bookworm-base}
    ;;
  *) fail "SMOKE_ENGINE must be docker or podman" ;;
esac
say "engine: ${engine[*]}, compose: ${compose[*]}"

# --- TLS (SMOKE_TLS=1) ----------------------------------------------------------------------
cli_mounts=()
cli_tls=()
if [ "${SMOKE_TLS:-0}" = 1 ]; then
  tls_dir=$work/tls
  rm -rf "$tls_dir"
  mkdir -p "$tls_dir"
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 1 -subj /CN=learner \
    -addext "subjectAltName=DNS:learner,DNS:localhost,IP:127.0.0.1" \
    -addext "basicConstraints=critical,CA:FALSE" \
    -keyout "$tls_dir/tls.key" -out "$tls_dir/tls.crt" 2>/dev/null || fail "openssl: the test certificate"
  # Self-signed: the certificate is its own CA. (Not a CA certificate: rustls refuses a
  # server certificate marked CA:TRUE, openssl's default for -x509: CaUsedAsEndEntity.)
  cp "$tls_dir/tls.crt" "$tls_dir/ca.crt"
  # The container user (10001) must read them: a throwaway test key.
  chmod 0755 "$tls_dir"
  chmod 0644 "$tls_dir"/*
  export HEXGAIT_TLS_DIR=$tls_dir
  # On the host's network (podman here) the actors reach the learner at 127.0.0.1.
  if [ "$SMOKE_ENGINE" = podman ]; then export HEXGAIT_TLS_NAME=localhost; fi
  compose_files+=(-f deploy/compose.tls.yaml)
  cli_mounts=(-v "$tls_dir:/tls:ro")
  cli_tls=(--tls-ca /tls/ca.crt)
  say "TLS: deploy/compose.tls.yaml with a self-signed certificate in $tls_dir"
fi

# --- the base image (podman here: no registry, so made with debootstrap) ---------------------
if ! "${engine[@]}" image exists "$base_image" 2>/dev/null \
  && ! "${engine[@]}" image inspect "$base_image" >/dev/null 2>&1; then
  if [ "$SMOKE_ENGINE" = docker ]; then
    "${engine[@]}" pull "$base_image"
  else
    say "making $base_image with debootstrap (Debian bookworm, minbase)"
    root=$work/rootfs
    rm -rf "$root"
    debootstrap --variant=minbase bookworm "$root" "${DEBIAN_MIRROR:-http://deb.debian.org/debian}" >"$work/debootstrap.log" 2>&1 \
      || { tail -20 "$work/debootstrap.log" >&2; fail "debootstrap"; }
    rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
    tar -C "$root" -c . | "${engine[@]}" import - "$base_image" >/dev/null
    rm -rf "$root"
  fi
fi

# --- the image ------------------------------------------------------------------------------
build=${SMOKE_BUILD:-prebuilt}
if [ "$build" = prebuilt ]; then
  if [ ! -x target/release/hexgait ] || [ ! -x target/release/hexgait-full ]; then
    say "building target/release/hexgait and hexgait-full"
    ./scripts/libtorch.sh
    cargo build --release --locked --bin hexgait --bin hexgait-full
  fi
  deploy/collect.sh target/release/hexgait target/image
fi
say "building $image (BINARY=$build)"
"${engine[@]}" build -f deploy/Dockerfile --build-arg BINARY="$build" \
  --build-arg BASE_IMAGE="$base_image" -t "$image" . >"$work/build.log" 2>&1 \
  || { tail -30 "$work/build.log" >&2; fail "the image build"; }
size=$("${engine[@]}" image inspect --format '{{.Size}}' "$image")
say "image $image: $((size / 1000000)) MB"

# --- the cluster ----------------------------------------------------------------------------
port=${HEXGAIT_PORT:-$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}
export HEXGAIT_PORT=$port
export HEXGAIT_TOKEN=${HEXGAIT_TOKEN:-smoke-$(od -An -N8 -tx1 /dev/urandom | tr -d ' \n')}
export COMPOSE_PROJECT_NAME=hexgait-smoke-$$
# Two actors, for every compose call (podman-compose counts a service's containers from it).
export HEXGAIT_ACTORS=2
dc() { "${compose[@]}" -p "$COMPOSE_PROJECT_NAME" "${compose_files[@]}" "$@"; }
teardown() {
  local rc=$?
  if [ "$rc" != 0 ]; then
    echo "smoke: the last lines of every container:" >&2
    dc logs --tail 20 >&2 2>&1 || true
  fi
  say "tearing down"
  dc down -v -t 30 >/dev/null 2>&1 || true
  # Whatever compose did not remove (a failed start): by the project's label.
  local left
  left=$("${engine[@]}" ps -aq --filter "label=com.docker.compose.project=$COMPOSE_PROJECT_NAME")
  [ -z "$left" ] || "${engine[@]}" rm -f $left >/dev/null 2>&1 || true
  "${engine[@]}" volume rm -f "${COMPOSE_PROJECT_NAME}_data" >/dev/null 2>&1 || true
  exit "$rc"
}
trap teardown EXIT

# The CLI in a throwaway container on the host's network (the learner's port is on 127.0.0.1).
cli() { "${engine[@]}" run --rm --network host -e HEXGAIT_TOKEN "${cli_mounts[@]}" "$image" "$@" "${cli_tls[@]}"; }
status() { cli status --server "127.0.0.1:$port" --json; }
field() { python3 -c "import json,sys; v=json.load(sys.stdin); print($1)"; }

say "starting the learner and 2 actors on 127.0.0.1:$port"
dc up -d >"$work/up.log" 2>&1 || { cat "$work/up.log" >&2; fail "compose up"; }
running=$("${engine[@]}" ps -q --filter "label=com.docker.compose.project=$COMPOSE_PROJECT_NAME" | wc -l)
[ "$running" = 3 ] || { cat "$work/up.log" >&2; fail "$running containers running, not 3 (a learner, 2 actors)"; }

# wait_for SECONDS WHAT PYTHON-CONDITION-ON-v
wait_for() {
  local until=$(($(date +%s) + $1)) s=""
  while [ "$(date +%s)" -lt "$until" ]; do
    if s=$(status 2>/dev/null) && [ "$(echo "$s" | field "bool($3)")" = True ]; then
      echo "$s"
      return 0
    fi
    sleep 3
  done
  echo "last status: $s" >&2
  fail "timed out waiting for $2"
}
# The compose health check (`hexgait health` in the learner's container). Podman runs health
# checks from systemd timers, which these machines lack, so run it once by hand there.
learner_id() {
  "${engine[@]}" ps -aq --filter "label=com.docker.compose.project=$COMPOSE_PROJECT_NAME" \
    --filter label=com.docker.compose.service=learner | head -1
}
healthy() {
  if [ "$SMOKE_ENGINE" = podman ]; then
    podman healthcheck run "$(learner_id)" >/dev/null 2>&1
  else
    [ "$(docker inspect --format '{{.State.Health.Status}}' "$(learner_id)")" = healthy ]
  fi
}
wait_healthy() {
  local until=$(($(date +%s) + $1))
  until healthy; do
    [ "$(date +%s)" -lt "$until" ] || fail "the learner's health check did not pass in $1 s"
    sleep 2
  done
}
wait_healthy 120
say "the learner's health check passes"
if [ "${SMOKE_TLS:-0}" = 1 ]; then
  # Once it answers over TLS, a plain-text client must get nothing.
  wait_for 120 "Status over TLS" 'True' >/dev/null
  if "${engine[@]}" run --rm --network host -e HEXGAIT_TOKEN "$image" \
    status --server "127.0.0.1:$port" --json >/dev/null 2>&1; then
    fail "a plain-text client got Status from the TLS learner"
  fi
  say "over TLS: Status answers with the CA, a plain-text client gets nothing"
fi

two_actors='len([a for a in v["actors"] if a["transitions"] > 0 and a["connected"]]) >= 2'
s=$(wait_for 300 "transitions from two actors" "$two_actors")
say "both actors deliver: $(echo "$s" | field '[(a["actor_id"], a["transitions"]) for a in v["actors"]]')"

plan=$(cli plan --server "127.0.0.1:$port" --env e3 --piles 150 --seed 1 \
  --start 0.3,0.6 --target 0.9,0.6 --max-steps 20 --json) || fail "the plan query"
say "a plan: $(echo "$plan" | field 'str(len(v.get("steps", []))) + " steps"')"

learner_started() { "${engine[@]}" inspect --format "{{.State.StartedAt}}" "$(learner_id)"; }
ids() { echo "$1" | field '" ".join(sorted(a["actor_id"] for a in v["actors"] if a["connected"]))'; }
ids0=$(ids "$s")
started0=$(learner_started)
replay0=$(echo "$s" | field 'v["replay_size"]')
received0=$(echo "$s" | field 'v["transitions_received"]')
actor_starts() {
  "${engine[@]}" ps -aq --filter "label=com.docker.compose.project=$COMPOSE_PROJECT_NAME" \
    --filter label=com.docker.compose.service=actor \
    | xargs "${engine[@]}" inspect --format "{{.State.StartedAt}}" | sort
}
actors_started0=$(actor_starts)
[ "$(echo "$actors_started0" | wc -l)" = 2 ] || fail "not 2 actor containers"
say "restarting the actors (replay $replay0)"
dc restart actor >>"$work/up.log" 2>&1 || fail "compose restart actor"
s=$(wait_for 240 "both actors to deliver again" \
  "v['transitions_received'] > $received0 + 500 and $two_actors")
[ "$(learner_started)" = "$started0" ] || fail "the learner restarted with the actors"
[ -z "$(comm -12 <(echo "$actors_started0") <(actor_starts))" ] || fail "not every actor restarted"
[ "$(ids "$s")" = "$ids0" ] || fail "the restarted actors came back as $(ids "$s"), not $ids0"
replay1=$(echo "$s" | field 'v["replay_size"]')
[ "$replay1" -ge "$replay0" ] || fail "the replay shrank from $replay0 to $replay1"
say "the learner went on: replay $replay0 -> $replay1, never restarted; the actors kept their ids ($ids0)"

updates1=$(echo "$s" | field 'v["updates"]')
say "restarting the learner (replay $replay1, $updates1 updates)"
dc restart learner >>"$work/up.log" 2>&1 || fail "compose restart learner"
wait_healthy 120
s=$(wait_for 300 "the learner to resume and both actors to deliver to it" \
  "v['replay_size'] >= $replay1 and v['updates'] >= $updates1 and $two_actors")
[ "$(learner_started)" != "$started0" ] || fail "the learner did not restart"
[ "$(ids "$s")" = "$ids0" ] || fail "after the learner's restart the actors are $(ids "$s"), not $ids0"
say "resumed: replay $(echo "$s" | field 'v["replay_size"]'), $(echo "$s" | field 'v["updates"]') updates, both actors deliver"

say "PASSED in $(($(date +%s) - t_start)) s (image $((size / 1000000)) MB)"
