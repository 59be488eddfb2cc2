# An autoil fleet on one Docker host (or the hub of a LAN fleet): router, store, success, reset,
# a learner (GPU or CPU: --profile gpu|cpu) and N simulated actor cells, all clients of the
# router over TLS with a password per role and the router's access control list
# (broker_cfg/lan-secure-*.json5).
#
# Once, from the repository root (HUB_IP: the address robot-side machines use for this host):
#   python broker_cfg/make_fleet_secrets.py --out deploy/fleet-secrets --host router \
#       --host HUB_IP --config-dir /etc/autoil/zenoh
#   sudo chown -R 10001:10001 deploy/fleet-secrets/roles  # the containers run as uid 10001
# Each service mounts only its own role's bundle (fleet-secrets/roles/ROLE: its client config and
# the CA certificate), so no container holds another role's password, and none the CA key.
#   docker build -f deploy/Dockerfile -t autoil:0.1.0 .
#   docker build -f deploy/Dockerfile.cuda -t autoil-cuda:0.1.0 .
# Then:
#   docker compose -f deploy/compose.yaml --profile gpu up -d --scale actor=4   # a GPU host
#   docker compose -f deploy/compose.yaml --profile cpu up -d --scale actor=4   # CPU only
#   docker compose -f deploy/compose.yaml run --rm status
#
# Robot-side machines join with `--config client-actor.json5 --connect tls/HUB_IP:7447`
# (deploy/systemd/). The official router image works instead of `autoil router`:
#   image: eclipse/zenoh:1.10.2, command: ["-c", "/etc/autoil/zenoh/router.json5"]
name: autoil

x-autoil: &autoil
  image: autoil:0.1.0
  restart: unless-stopped
  depends_on: [router]

services:
  router:
    image: autoil:0.1.0
    restart: unless-stopped
    command: ["router", "--config", "/etc/autoil/zenoh/router.json5"]
    ports: ["7447:7447"]
    volumes:
      - ./fleet-secrets/roles/router:/etc/autoil/zenoh:ro

  store:
    <<: *autoil
    command: ["store", "--root", "/data/store",
              "--config", "/etc/autoil/zenoh/client-store.json5",
              "--set", "store.checkpoint_public_key=\"/etc/autoil/zenoh/checkpoint-signing.pub\""]
    volumes:
      - ./fleet-secrets/roles/store:/etc/autoil/zenoh:ro
      - store-data:/data

  success:
    <<: *autoil
    command: ["success", "--config", "/etc/autoil/zenoh/client-success.json5"]
    volumes:
      - ./fleet-secrets/roles/success:/etc/autoil/zenoh:ro

  reset:
    <<: *autoil
    command: ["reset", "--accounting", "/data/reset_accounting.json",
              "--config", "/etc/autoil/zenoh/client-reset.json5"]
    volumes:
      - ./fleet-secrets/roles/reset:/etc/autoil/zenoh:ro
      - reset-data:/data

  # The learner, one of two: `--profile gpu` (the CUDA image, one NVIDIA GPU reserved: `up`
  # fails on a host without one) or `--profile cpu` (the CPU image, the smoke-size experiment).
  # Without a profile the fleet runs no learner (collection only).
  learner:
    <<: *autoil
    image: autoil-cuda:0.1.0
    profiles: [gpu]
    # signs every checkpoint announcement: a secure fleet accepts only signed checkpoints
    command: ["learner", "--config", "/app/configs/lift.toml", "--work-dir", "/data/learner",
              "--config", "/etc/autoil/zenoh/client-learner.json5",
              "--set", "learner.signing_key=\"/etc/autoil/zenoh/checkpoint-signing.key\""]
    volumes:
      - ./fleet-secrets/roles/learner:/etc/autoil/zenoh:ro
      - learner-data:/data
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  learner-cpu:
    <<: *autoil
    profiles: [cpu]
    command: ["learner", "--config", "/app/configs/lift_smoke.toml", "--work-dir", "/data/learner",
              "--config", "/etc/autoil/zenoh/client-learner.json5",
              "--set", "learner.signing_key=\"/etc/autoil/zenoh/checkpoint-signing.key\""]
    volumes:
      - ./fleet-secrets/roles/learner:/etc/autoil/zenoh:ro
      - learner-data:/data

  # One simulated cell per replica (`--scale actor=N`, or AUTOIL_ACTORS=N). The cell id comes
  # from the container's host name, so every replica is its own cell; the shell only fills it in.
  # Each replica starts every episode from the reset service's verified plan. Use
  # `--policy learned --checkpoint-policy dp-lift` to roll out the learner's checkpoints.
  actor:
    <<: *autoil
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        exec autoil actor --cell sim-$${HOSTNAME} --env Lift --policy scripted
        --follow-resets --spool /var/lib/autoil/spool
        --config /etc/autoil/zenoh/client-actor.json5
        --set actor.checkpoint_public_key=\"/etc/autoil/zenoh/checkpoint-signing.pub\"
    volumes:
      - ./fleet-secrets/roles/actor:/etc/autoil/zenoh:ro
    stop_grace_period: 90s
    deploy:
      replicas: ${AUTOIL_ACTORS:-2}

  # `docker compose run --rm status`: who is on the bus.
  status:
    <<: *autoil
    restart: "no"
    profiles: [tools]
    command: ["status", "--config", "/etc/autoil/zenoh/client-operator.json5"]
    volumes:
      - ./fleet-secrets/roles/operator:/etc/autoil/zenoh:ro

volumes:
  store-data:
  reset-data:
  learner-data:
