# The policy server, a closed-loop evaluation in the simulation against it, and Prometheus
# scraping its metrics (docs/deploy.md, "Docker Compose"). From the repository root:
#   docker compose -f deploy/compose.yaml up --build
#   docker compose -f deploy/compose.yaml logs eval            # the evaluation's table
#   docker compose -f deploy/compose.yaml cp eval:/var/lib/diffclone/eval.json .
# Ports on the host: 50051 gRPC, 9090 the server's metrics, 9091 Prometheus' web UI.
name: diffclone

# Two images of the one Dockerfile: the server's (no simulation run-time in it) and the
# simulation's, each under its own name.
services:
  server:
    build:
      context: ..
      dockerfile: Dockerfile
      target: server
    image: diffclone:latest
    command: ["--weights", "/models/pour.bin", "--port", "50051", "--metrics_port", "9090",
              "--grace_period", "10s"]
    ports:
      - "50051:50051"
      - "9090:9090"
    volumes:
      # A named volume starts with the image's /models/pour.bin. To serve your own files,
      # bind-mount a folder instead (./models:/models:ro) and name them in --weights.
      - models:/models
    # docker compose stop: SIGTERM, then --grace_period to drain, then SIGKILL after this.
    stop_grace_period: 20s
    restart: unless-stopped
    # The image's HEALTHCHECK (diffclone_client health) marks it healthy once it serves.

  eval:
    build:
      context: ..
      dockerfile: Dockerfile
      target: sim
    image: diffclone-sim:latest
    depends_on:
      server:
        condition: service_healthy
    entrypoint: ["/opt/diffclone/bin/diffclone_sim"]
    command: ["eval", "--server", "server:50051",
              "--scene", "/opt/diffclone/share/diffclone/sim/pour.xml",
              "--episodes", "5", "--seed", "0",
              "--json", "/var/lib/diffclone/eval.json",
              "--video", "/var/lib/diffclone/rollout0.mp4"]
    volumes:
      - eval:/var/lib/diffclone
    restart: "no"

  prometheus:
    # Debian's prometheus package (deploy/prometheus/Dockerfile), web UI on :9091.
    build:
      context: prometheus
    image: diffclone-prometheus:latest
    depends_on:
      - server
    ports:
      - "9091:9090"
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus:/var/lib/prometheus
    restart: unless-stopped

volumes:
  models: {}
  eval: {}
  prometheus: {}
