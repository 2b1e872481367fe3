# Multi-stage build of the DRAMA planning service. Build from the repository root:
#   docker build -f docker/Dockerfile -t drama-planner .
# The build step is the one .ci/run runs (cargo build --release --locked --bin drama), so CI exercises it.
# protox compiles the protos in pure Rust: no protoc, no downloads besides the crate registry.

FROM rust:1.95-bookworm AS build
# nasm: libjpeg-turbo's SIMD JPEG decoder (mozjpeg-sys), as .ci/run installs it.
RUN apt-get update && apt-get install -y --no-install-recommends nasm && rm -rf /var/lib/apt/lists/*
WORKDIR /src
# Dependencies first, so that code changes do not rebuild the ~290 crates.
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto proto
RUN mkdir -p src benches && echo 'fn main() {}' > src/main.rs && touch src/lib.rs \
    && for b in $(sed -n 's/^path = "benches\/\(.*\)"$/\1/p' Cargo.toml); do echo 'fn main() {}' > "benches/$b"; done \
    && cargo build --release --locked --bin drama || true
COPY . .
RUN touch src/main.rs src/lib.rs && cargo build --release --locked --bin drama \
    && strip target/release/drama

FROM debian:bookworm-slim
RUN groupadd --system --gid 10001 drama && useradd --system --uid 10001 --gid drama --no-create-home drama
COPY --from=build /src/target/release/drama /usr/local/bin/drama
USER drama:drama
ENV DRAMA_HTTP_ADDR=0.0.0.0:8080 DRAMA_GRPC_ADDR=0.0.0.0:50051 RUST_LOG=info
EXPOSE 8080 50051
# Ready = weights loaded and a warm-up batch done; probed with the binary itself (no curl in the image): /readyz
# on 127.0.0.1:8080, over https pinned to the service's own certificate when DRAMA_TLS_CERT is set (with mutual
# TLS, give the probe a client certificate: DRAMA_HEALTHCHECK_CERT and DRAMA_HEALTHCHECK_KEY).
HEALTHCHECK --interval=10s --timeout=3s --start-period=120s --retries=3 \
    CMD ["drama", "healthcheck"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["drama"]
CMD ["serve"]
