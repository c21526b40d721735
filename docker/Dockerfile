# impactometer service image. Build from the repository root:
#   docker build -f docker/Dockerfile -t impactometer .
# The build step is the README's: cargo build --release --locked

# -- build stage: the same toolchain as the project's machines, locked dependencies --------
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY src ./src
COPY benches ./benches
COPY tests ./tests
COPY maps ./maps
# The page and its example traces are embedded in the binary.
COPY web ./web
RUN cargo build --release --locked --bin impactometer

# -- runtime stage: small, non-root, the maps baked in (a volume can replace them) ---------
FROM debian:bookworm-slim
# The system's CA bundle: `serve --mqtt mqtts://...` and an https valve webhook trust it when no
# --mqtt-ca / --valve-webhook-ca is given.
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates \
 && rm -rf /var/lib/apt/lists/*
# uid and gid 10001, the ids the Kubernetes manifests run as.
RUN groupadd --system --gid 10001 impactometer \
 && useradd --system --uid 10001 --gid 10001 --no-create-home --shell /usr/sbin/nologin impactometer
# The impact record's folder, owned by the user (a new volume mounted here takes this owner).
# Not in the maps folder: that one is root-owned here and often mounted read-only, and the
# server's default record is impacts.sqlite inside it, which the user could not create.
RUN install -d -o 10001 -g 10001 -m 0750 /data
COPY --from=build /src/target/release/impactometer /usr/local/bin/impactometer
COPY maps /opt/impactometer/maps
# IMPACTOMETER_RECORD: an SQLite file on the /data volume (one container); replicas sharing
# a record set a postgres:// URL instead, `off` keeps none.
ENV IMPACTOMETER_ADDR=0.0.0.0:8080 \
    IMPACTOMETER_MAPS=/opt/impactometer/maps \
    IMPACTOMETER_RECORD=/data/impacts.sqlite \
    IMPACTOMETER_LOG_FORMAT=json
VOLUME ["/opt/impactometer/maps", "/data"]
EXPOSE 8080
USER 10001
# The binary probes its own /healthz (no curl in the image).
HEALTHCHECK --interval=10s --timeout=3s --start-period=5s --retries=3 CMD ["impactometer", "healthcheck"]
# SIGTERM: stop accepting, finish in-flight requests, exit 0.
STOPSIGNAL SIGTERM
ENTRYPOINT ["impactometer"]
CMD ["serve"]
