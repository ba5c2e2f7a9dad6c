# The DiffClone images (docs/deploy.md): two targets of one build.
#   docker build -t diffclone:latest .                      the policy server (the last stage)
#   docker build --target sim -t diffclone-sim:latest .     the simulation and the robot client
#   docker run --rm -p 50051:50051 -p 9090:9090 diffclone:latest
# The server image serves the built-in default model, /models/pour.bin. Mount your own model
# folder on /models, then name your files: ... diffclone:latest --weights /models/scoop.bin
#
# The build stage runs the project's own scripts: scripts/install_deps.sh (the packages CI
# installs) and deploy/docker/stage.sh (the Release build, installed per image into
# /opt/stage/server and /opt/stage/sim; the CI test tests/deploy/image_test.py runs and checks it
# the same way). Each image holds only its staged folder and the runtime libraries listed in
# deploy/docker/server-packages.txt or sim-packages.txt: the server's has no MuJoCo, no
# renderer and no video I/O. Only Debian packages are downloaded, by apt-get.
# With the legacy builder (DOCKER_BUILDKIT=0), --target builds every stage before the target
# too; BuildKit, the default since Docker 23, builds only the stages the target needs.

FROM debian:12 AS build
COPY scripts/install_deps.sh /src/scripts/install_deps.sh
RUN /src/scripts/install_deps.sh && rm -rf /var/lib/apt/lists/*
COPY . /src
WORKDIR /src
RUN BUILD_DIR=/src/build-image deploy/docker/stage.sh /opt/stage

# What both images share: the unprivileged user with a fixed numeric id (Kubernetes'
# runAsNonRoot checks the number), and its working folder.
FROM debian:12-slim AS runtime
RUN groupadd --system --gid 10001 diffclone \
    && useradd --system --uid 10001 --gid 10001 --home-dir /var/lib/diffclone --create-home \
       --shell /usr/sbin/nologin diffclone
WORKDIR /var/lib/diffclone

# The simulation: `diffclone_sim eval --server HOST:50051 --scene
# /opt/diffclone/share/diffclone/sim/pour.xml` (compose.yaml's eval job), and diffclone_robot.
# It renders on Mesa's software EGL, so it needs no GPU.
FROM runtime AS sim
COPY deploy/docker/apt-install.sh deploy/docker/sim-packages.txt /tmp/
RUN sh /tmp/apt-install.sh /tmp/sim-packages.txt && rm /tmp/apt-install.sh /tmp/sim-packages.txt
COPY --from=build /opt/stage/sim /opt/diffclone
ENV PATH=/opt/diffclone/bin:$PATH
USER 10001:10001
ENTRYPOINT ["/opt/diffclone/bin/diffclone_sim"]

# The policy server, the default target.
FROM runtime AS server
COPY deploy/docker/apt-install.sh deploy/docker/server-packages.txt /tmp/
RUN sh /tmp/apt-install.sh /tmp/server-packages.txt \
    && rm /tmp/apt-install.sh /tmp/server-packages.txt
COPY --from=build /opt/stage/server /opt/diffclone
# The default model, in the models volume, its only copy: a fresh named volume starts with it.
COPY --from=build /opt/stage/models/pour.bin /models/pour.bin
ENV PATH=/opt/diffclone/bin:$PATH \
    OMP_WAIT_POLICY=passive
VOLUME ["/models"]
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
