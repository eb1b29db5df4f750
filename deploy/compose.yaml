# docker compose (or podman-compose) for one run: a Zenoh router, the learner, the detector
# and two actors, each its own container, every link on TLS with user/password auth.
# deploy/container_check.sh brings exactly this file up with podman-compose (on a CPU, with a
# small config) and checks it trains; deploy/README.md ("Containers") walks through it.
#
#   podman build -t gcrl:0.1.0 . && podman build -t gcrl-router:0.1.0 --target router .
#   bash deploy/make_secrets.sh deploy/secrets      # password, users file, CA, router certificate
#   docker compose -f deploy/compose.yaml up -d     # CPU only
#   docker compose -f deploy/compose.yaml -f deploy/compose.gpu.yaml up -d   # learner + detector on a GPU
#
# Set GCRL_IMAGE / GCRL_ROUTER_IMAGE for other image tags, GCRL_CONFIG_DIR for another run
# config (a directory with run.toml and router.toml), GCRL_SECRETS_DIR for the secrets.
# More actors: copy an actorN block with the next --id. Actors on other hosts connect to this
# host's published port 7447 (give make_secrets.sh this host's name so the certificate names it).

x-gcrl: &gcrl
  image: ${GCRL_IMAGE:-gcrl:0.1.0}
  working_dir: /work
  volumes:
    - ${GCRL_CONFIG_DIR:-./configs/cluster}:/config:ro   # run.toml and router.toml
    - gcrl-runs:/work/runs              # one volume for the run: checkpoints, metrics, logs, rollouts
  secrets:                              # files at /etc/gcrl/secrets, never on a command line
    - {source: zenoh_password, target: /etc/gcrl/secrets/zenoh_password}
    - {source: tls_ca, target: /etc/gcrl/secrets/tls_ca.pem}
  depends_on:
    config-check: {condition: service_completed_successfully}
    gcrl-router: {condition: service_started}
  # A role that crashes is started again, at most 3 times. A configuration error (exit 78) is
  # caught once, before any role starts, by config-check below.
  restart: on-failure:3

x-actor: &actor
  <<: *gcrl
  # Each actor needs a distinct --id (it seeds its envs and names its chunks).

services:
  # Checks the config once (gcrl config exits 78 on an error and says which key); nothing
  # else starts unless it passed, so a bad config is one message, not a restart loop.
  config-check:
    image: ${GCRL_IMAGE:-gcrl:0.1.0}
    volumes:
      - ${GCRL_CONFIG_DIR:-./configs/cluster}:/config:ro
    command: ["config", "/config/run.toml"]
    restart: "no"

  gcrl-router:
    image: ${GCRL_ROUTER_IMAGE:-gcrl-router:0.1.0}
    volumes:
      - ${GCRL_CONFIG_DIR:-./configs/cluster}:/config:ro
    secrets:
      - {source: zenoh_users, target: /etc/gcrl/secrets/zenoh_users}
      - {source: tls_ca, target: /etc/gcrl/secrets/tls_ca.pem}
      - {source: tls_router_cert, target: /etc/gcrl/secrets/tls_router.pem}
      - {source: tls_router_key, target: /etc/gcrl/secrets/tls_router.key}
    command: ["router", "/config/router.toml", "--listen", "tls/0.0.0.0:7447"]
    ports: ["7447:7447"]
    restart: on-failure:3

  learner:
    <<: *gcrl
    # A restarted container continues from its checkpoint, or starts over before the first one.
    entrypoint: ["sh", "-c"]
    command: ["exec gcrl learner /config/run.toml --connect tls/gcrl-router:7447
              $( [ -e runs/multihost/checkpoints/latest.pt ] && echo --resume || echo --fresh )"]

  detector:
    <<: *gcrl
    command: ["detector", "/config/run.toml", "--connect", "tls/gcrl-router:7447"]
    volumes:
      - ${GCRL_CONFIG_DIR:-./configs/cluster}:/config:ro
      - gcrl-runs:/work/runs
      - ${GCRL_MODELS_DIR:-/models}:/models:ro   # detector.model_dir points here; nothing is downloaded

  actor0:
    <<: *actor
    command: ["actor", "/config/run.toml", "--id", "0", "--connect", "tls/gcrl-router:7447"]

  actor1:
    <<: *actor
    command: ["actor", "/config/run.toml", "--id", "1", "--connect", "tls/gcrl-router:7447"]

volumes:
  gcrl-runs: {}

secrets:                                # made by deploy/make_secrets.sh
  zenoh_password: {file: "${GCRL_SECRETS_DIR:-./secrets}/zenoh_password"}
  zenoh_users: {file: "${GCRL_SECRETS_DIR:-./secrets}/zenoh_users"}
  tls_ca: {file: "${GCRL_SECRETS_DIR:-./secrets}/tls_ca.pem"}
  tls_router_cert: {file: "${GCRL_SECRETS_DIR:-./secrets}/tls_router.pem"}
  tls_router_key: {file: "${GCRL_SECRETS_DIR:-./secrets}/tls_router.key"}
