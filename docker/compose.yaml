# The planning service and a Prometheus that scrapes it. From the repository root:
#   docker compose -f docker/compose.yaml up --build
# REST on :8080, gRPC on :50051, Prometheus UI on :9090.
services:
  planner:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: drama-planner:latest
    ports:
      - "8080:8080"
      - "50051:50051"
    environment:
      RUST_LOG: info
      DRAMA_DRAIN_GRACE_MS: "5000"
      DRAMA_SHUTDOWN_TIMEOUT_MS: "20000"
      # `bf16` runs the network's trunks on AMX tiles where the host CPU has them (about 3x faster on a
      # Sapphire/Emerald Rapids host); it falls back to fp32, with a warning, elsewhere.
      DRAMA_PRECISION: "${DRAMA_PRECISION:-fp32}"
      # Bearer tokens (comma-separated): set DRAMA_AUTH_TOKENS in the shell or an .env file to require one on
      # every call; health, /metrics and the web page stay open (DRAMA_AUTH_EXEMPT), so probes, Prometheus and a
      # browser need none.
      # For a tokens file that can be rotated with SIGHUP, mount it and set DRAMA_AUTH_TOKENS_FILE instead.
      DRAMA_AUTH_TOKENS: "${DRAMA_AUTH_TOKENS:-}"
      # Traces: add DRAMA_OTLP_ENDPOINT: http://otel-collector:4317 (and a collector service) to export the
      # request spans over OTLP.
      # TLS on both ports: mount a folder with the certificate and key (the volume below) and uncomment these
      # (the third one for mutual TLS); renewed files are picked up without a restart. The image's HEALTHCHECK
      # then probes over https (with mutual TLS, also set DRAMA_HEALTHCHECK_CERT and DRAMA_HEALTHCHECK_KEY).
      # DRAMA_TLS_CERT: /tls/server.pem
      # DRAMA_TLS_KEY: /tls/server.key
      # DRAMA_TLS_CLIENT_CA: /tls/ca.pem
    # volumes:
    #   - ./tls:/tls:ro
    # Longer than drain grace + shutdown timeout, so SIGKILL never cuts a drain short.
    stop_grace_period: 30s
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v2.53.0
    command: ["--config.file=/etc/prometheus/prometheus.yml"]
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports:
      - "9090:9090"
    depends_on:
      - planner
