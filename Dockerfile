# The DiffClone policy server as a container image (docs/deploy.md).
#   docker build -t diffclone:latest .
#   docker run --rm -p 50051:50051 -p 9090:9090 diffclone:latest
# It serves the built-in default model, /models/pour.bin. Mount your own model folder on
# /models, then name your files: ... diffclone:latest --weights /models/scoop.bin
#
# The build stage runs the project's own scripts: scripts/install_deps.sh (the packages CI
# installs) and deploy/docker/stage.sh (the Release build and install, which the CI test
# tests/deploy/image_test.py runs and checks the same way). The runtime stage holds only the
# staged programs and the runtime libraries listed in deploy/docker/runtime-packages.txt.
# Only Debian packages are downloaded, by apt-get.

FROM debian:12 AS build
COPY scripts/install_deps.sh /src/scripts/install_deps.sh
RUN /src/scripts/install_deps.sh && rm -rf /var/lib/apt/lists/*
COPY . /src
WORKDIR /src
RUN BUILD_DIR=/src/build-image deploy/docker/stage.sh /opt/diffclone

FROM debian:12-slim AS runtime
COPY deploy/docker/runtime-packages.txt /tmp/runtime-packages.txt
RUN apt-get update \
    && sed 's/#.*//' /tmp/runtime-packages.txt \
       | DEBIAN_FRONTEND=noninteractive xargs apt-get install -y --no-install-recommends \
    && rm -rf /var/lib/apt/lists/* /tmp/runtime-packages.txt
# An unprivileged user with a fixed numeric id (Kubernetes' runAsNonRoot checks the number).
RUN groupadd --system --gid 10001 diffclone \
    && useradd --system --uid 10001 --gid 10001 --home-dir /var/lib/diffclone --create-home \
       --shell /usr/sbin/nologin diffclone
COPY --from=build /opt/diffclone /opt/diffclone
# The default model, in the models volume: a fresh named volume starts with it.
COPY --from=build /opt/diffclone/share/diffclone/models/pour.bin /models/pour.bin
ENV PATH=/opt/diffclone/bin:$PATH \
    OMP_WAIT_POLICY=passive
VOLUME ["/models"]
WORKDIR /var/lib/diffclone
USER 10001:10001
# gRPC (diffclone.v1.Policy, grpc.health.v1, reflection) and the Prometheus metrics: the
# server's default --port and --metrics_port.
EXPOSE 50051 9090
# The project's own probe: grpc.health.v1 Check of diffclone.v1.Policy, exit 0 when SERVING.
# Warm-up takes seconds, hence the start period. With TLS on, override it (docs/deploy.md).
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=3 \
    CMD ["/opt/diffclone/bin/diffclone_client", "health", "--target", "localhost:50051", "--timeout", "3s"]
ENTRYPOINT ["/opt/diffclone/bin/diffclone_server"]
CMD ["--weights", "/models/pour.bin", "--port", "50051", "--metrics_port", "9090"]
