# An autoil fleet on one Docker host (or the hub of a LAN fleet): router, store, success, reset,
# a learner (GPU or CPU: --profile gpu|cpu) and N simulated cells, all clients of the router over
# TLS with a password per service role, an identity per cell, and the router's access control
# list (broker_cfg/lan-secure-*.json5).
#
# Once, from the repository root (HUB_IP: the address robot-side machines use for this host):
#   python broker_cfg/make_fleet_secrets.py --out deploy/fleet-secrets --host router \
#       --host HUB_IP --config-dir /etc/autoil/zenoh --cells 4
#   sudo chown -R 10001:10001 deploy/fleet-secrets/roles  # the containers run as uid 10001
# Each service mounts only its own role's bundle (fleet-secrets/roles/ROLE: its client config and
# the CA certificate), each cell only its own (roles/actor-CELL, in the generated
# fleet-secrets/compose.cells.yaml), so no container holds another's password, none the CA key.
#   docker build -f deploy/Dockerfile -t autoil:0.1.0 .
#   docker build -f deploy/Dockerfile.cuda -t autoil-cuda:0.1.0 .
# Then (C="-f deploy/compose.yaml -f deploy/fleet-secrets/compose.cells.yaml"):
#   docker compose $C --profile gpu up -d      # a GPU host
#   docker compose $C --profile cpu up -d      # CPU only
#   docker compose $C run --rm status
# Add a cell (the others keep their identities; the router rereads users and rules at start):
#   python broker_cfg/make_fleet_secrets.py --out deploy/fleet-secrets --host router \
#       --host HUB_IP --config-dir /etc/autoil/zenoh --cell cell-4 \
#     && docker compose $C restart router && docker compose $C up -d
#
# Robot-side machines join with their cell's own `--config client-actor-CELL.json5 --connect
# tls/HUB_IP:7447` (deploy/systemd/). The official router image works instead of `autoil router`:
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

  # The simulated cells are not here: every cell has its own identity, so each is a service of
  # its own that mounts only its own bundle. make_fleet_secrets.py writes them into
  # fleet-secrets/compose.cells.yaml (one per --cell / --cells), to be passed as a second file:
  #   docker compose -f deploy/compose.yaml -f deploy/fleet-secrets/compose.cells.yaml up -d

  # `docker compose run --rm status`: who is on the bus (read-only credentials: a viewer may
  # not tag episodes, resolve requests or touch an e-stop).
  status:
    <<: *autoil
    restart: "no"
    profiles: [tools]
    command: ["status", "--config", "/etc/autoil/zenoh/client-viewer.json5"]
    volumes:
      - ./fleet-secrets/roles/viewer:/etc/autoil/zenoh:ro

volumes:
  store-data:
  reset-data:
  learner-data:
