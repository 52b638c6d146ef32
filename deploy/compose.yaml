# A local hexgait cluster: one learner, N actors, each actor with its own TFM workers.
#
#   export HEXGAIT_TOKEN=$(openssl rand -hex 32)        # the write token: the roles only
#   export HEXGAIT_READ_TOKEN=$(openssl rand -hex 32)   # optional: Status, Describe, Plan only
#   docker compose -f deploy/compose.yaml up -d                    # or podman-compose
#   docker compose -f deploy/compose.yaml up -d --scale actor=4      # or HEXGAIT_ACTORS=4
#   hexgait status --server 127.0.0.1:50051                        # sends HEXGAIT_READ_TOKEN
#
# The learner keeps its run (checkpoints, the replay log, scalars, evaluations) on the named
# volume `data` and resumes from it when it is restarted or recreated. Each actor container runs
# `hexgait actor --spawn-tfm-workers`: its TFM workers are processes of the same container, so they
# share its IPC namespace (/dev/shm) and /tmp (iceoryx2's folder) and its user, and nothing with
# another actor's. An actor's id is drawn once per container (kept in /data/actor-id of its own
# filesystem, which `restart` keeps), so a restarted actor resends its spool under the same
# sequence stream; a recreated container is a new actor. Where containers can only use
# the host's network (podman on this project's machines), add deploy/compose.host.yaml.
# TLS between the roles (optional): add deploy/compose.tls.yaml, which mounts the certificates
# and sets HEXGAIT_TLS_SERVER_ARGS and HEXGAIT_TLS_CLIENT_ARGS below (deploy/README.md).
name: hexgait

x-role: &role
  image: ${HEXGAIT_IMAGE:-localhost/hexgait:latest}
  restart: unless-stopped
  entrypoint: ["/bin/sh", "-c"]

services:
  learner:
    <<: *role
    command:
      - >-
        if [ -f /data/run/checkpoint.json ];
        then exec hexgait learner --out /data/run --listen "$$HEXGAIT_LISTEN" --resume
        $$HEXGAIT_TLS_SERVER_ARGS;
        else exec hexgait learner --out /data/run --listen "$$HEXGAIT_LISTEN"
        --env "$$HEXGAIT_ENV" --piles "$$HEXGAIT_PILES" --seed "$$HEXGAIT_SEED" $$HEXGAIT_LEARNER_ARGS
        $$HEXGAIT_TLS_SERVER_ARGS;
        fi
    environment:
      HEXGAIT_TOKEN: ${HEXGAIT_TOKEN:?set HEXGAIT_TOKEN, e.g. export HEXGAIT_TOKEN=$(openssl rand -hex 32)}
      # The read token (Status, Describe, Plan); empty: none, the write token opens everything.
      HEXGAIT_READ_TOKEN: ${HEXGAIT_READ_TOKEN:-}
      HEXGAIT_LISTEN: ${HEXGAIT_LISTEN:-0.0.0.0:50051}
      HEXGAIT_ENV: ${HEXGAIT_ENV:-e3}
      HEXGAIT_PILES: ${HEXGAIT_PILES:-150}
      HEXGAIT_SEED: ${HEXGAIT_SEED:-1}
      # More flags for a new run, e.g. "--obs local --agent-config /data/agent.json".
      HEXGAIT_LEARNER_ARGS: ${HEXGAIT_LEARNER_ARGS:-}
      # TLS (deploy/compose.tls.yaml sets both): the server's flags, and the health check's.
      HEXGAIT_TLS_SERVER_ARGS: ${HEXGAIT_TLS_SERVER_ARGS:-}
      HEXGAIT_TLS_CLIENT_ARGS: ${HEXGAIT_TLS_CLIENT_ARGS:-}
    ports:
      # Plan and Status clients on this machine only.
      - "127.0.0.1:${HEXGAIT_PORT:-50051}:50051"
    volumes:
      - data:/data
    healthcheck:
      test: ["CMD-SHELL", "hexgait health --server 127.0.0.1:$${HEXGAIT_LISTEN##*:} $$HEXGAIT_TLS_CLIENT_ARGS"]
      interval: 5s
      timeout: 10s
      retries: 60
      start_period: 10s
    # SIGTERM: the learner takes what is in flight, writes its checkpoint, then exits.
    stop_grace_period: 90s

  actor:
    <<: *role
    command:
      - >-
        [ -s /data/actor-id ] || od -An -N6 -tx1 /dev/urandom | tr -d ' \n' > /data/actor-id;
        exec hexgait actor --learner "$$HEXGAIT_LEARNER" --id "actor-$$(cat /data/actor-id)"
        --spool /data/spool --tfm-workers "$$HEXGAIT_TFM_WORKERS" --spawn-tfm-workers
        $$HEXGAIT_ACTOR_ARGS $$HEXGAIT_TLS_CLIENT_ARGS
    environment:
      HEXGAIT_TOKEN: ${HEXGAIT_TOKEN:?set HEXGAIT_TOKEN}
      HEXGAIT_LEARNER: ${HEXGAIT_LEARNER:-learner:50051}
      HEXGAIT_TFM_WORKERS: ${HEXGAIT_TFM_WORKERS:-2}
      HEXGAIT_ACTOR_ARGS: ${HEXGAIT_ACTOR_ARGS:-}
      HEXGAIT_TLS_CLIENT_ARGS: ${HEXGAIT_TLS_CLIENT_ARGS:-}
    # `--scale actor=N` (docker compose) or HEXGAIT_ACTORS=N (also podman-compose 1.0, whose
    # --scale does nothing).
    deploy:
      mode: replicated
      replicas: ${HEXGAIT_ACTORS:-1}
    # iceoryx2's segments between the actor and its workers live here.
    shm_size: 1gb
    depends_on:
      - learner
    # SIGTERM: the actor delivers what it holds (its spool keeps the rest), stops its workers.
    stop_grace_period: 60s

volumes:
  data: {}
