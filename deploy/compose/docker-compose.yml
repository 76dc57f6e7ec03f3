# preco on one box: a coordinator, a learner and 4 actors, with mutual TLS
# between them and bearer tokens (D26). Works with docker-compose 1.29 and
# Compose v2 (file format 2.4: `scale`, `depends_on` conditions).
#
#   deploy/docker/build.sh                      # the image preco:local
#   docker-compose -f deploy/compose/docker-compose.yml up -d
#   deploy/compose/credentials.sh ./preco-client   # ca.crt and user-token
#   preco submit pretrain --tls-ca preco-client/ca.crt --token-file preco-client/user-token --watch
#
# Only the job API is published on the host, on 127.0.0.1:50051 (override
# the host port with PRECO_PORT); metrics on 127.0.0.1:9091 and :9092.
version: "2.4"

x-node: &node
  image: ${PRECO_IMAGE:-preco:local}
  restart: unless-stopped
  stop_grace_period: 15s
  environment: &node-env
    RUST_LOG: ${RUST_LOG:-info}
    PRECO_TLS_CERT: /etc/preco/tls.crt
    PRECO_TLS_KEY: /etc/preco/tls.key
    PRECO_TLS_CA: /etc/preco/ca.crt
    # Nodes send (and the learner accepts) the cluster's token.
    PRECO_TOKEN_FILE: /etc/preco/token
  volumes:
    - pki:/etc/preco:ro

services:
  # Makes the CA, the node certificate and the tokens once, into the `pki`
  # volume; later runs keep them.
  pki:
    image: ${PRECO_IMAGE:-preco:local}
    restart: "no"
    command: ["pki", "--out", "/etc/preco", "--hosts", "coordinator,learner,localhost,127.0.0.1"]
    volumes:
      - pki:/etc/preco

  coordinator:
    <<: *node
    command:
      - coordinator
      - --listen=0.0.0.0:50051
      - --store=/data/jobs.redb
      - --health-listen=0.0.0.0:50061
      - --metrics=0.0.0.0:9091
    environment:
      <<: *node-env
      # The coordinator accepts the cluster's token and the users'.
      PRECO_TOKEN_FILE: /etc/preco/tokens
      PRECO_LEASE_MS: ${PRECO_LEASE_MS:-3000}
    volumes:
      - pki:/etc/preco:ro
      - coordinator-data:/data
    ports:
      - "127.0.0.1:${PRECO_PORT:-50051}:50051"
      - "127.0.0.1:${PRECO_METRICS_PORT:-9091}:9091"
    healthcheck:
      test: ["CMD", "/usr/local/bin/preco", "healthcheck", "--plaintext", "127.0.0.1:50061"]
      interval: 2s
      timeout: 5s
      retries: 30
    depends_on:
      pki:
        condition: service_completed_successfully

  learner:
    <<: *node
    hostname: learner
    command:
      - learner
      - --coordinator=coordinator:50051
      - --listen=0.0.0.0:50052
      - --advertise=learner:50052
      - --data=/data
      - --learner-id=learner-0
      - --health-listen=0.0.0.0:50062
      - --metrics=0.0.0.0:9092
    volumes:
      - pki:/etc/preco:ro
      - learner-data:/data
    ports:
      - "127.0.0.1:${PRECO_LEARNER_METRICS_PORT:-9092}:9092"
    healthcheck:
      test: ["CMD", "/usr/local/bin/preco", "healthcheck", "--plaintext", "127.0.0.1:50062"]
      interval: 2s
      timeout: 5s
      retries: 30
    depends_on:
      coordinator:
        condition: service_healthy

  actor:
    <<: *node
    scale: 4
    command:
      - actor
      - --coordinator=coordinator:50051
      - --health-listen=0.0.0.0:50063
      - --metrics=0.0.0.0:9093
    expose:
      - "9093"
    healthcheck:
      test: ["CMD", "/usr/local/bin/preco", "healthcheck", "--plaintext", "127.0.0.1:50063"]
      interval: 2s
      timeout: 5s
      retries: 30
    depends_on:
      learner:
        condition: service_healthy

volumes:
  pki:
  coordinator-data:
  learner-data:
