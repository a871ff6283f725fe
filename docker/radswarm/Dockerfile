# The radswarm image: the `gcs` and `sitl-sim` console scripts, nothing else.
#
# Build from the repository root (the context is the source tree):
#   docker build -f docker/radswarm/Dockerfile -t radswarm .
#
# No key or site config is baked in: mount the deployment TOML, the MAVLink
# signing key and the Zenoh credentials at run time (see docker/README.md).

FROM python:3.11-slim AS build
# A compiler for any dependency without a wheel for this platform (e.g. arm64 boards).
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY pyproject.toml README.md ./
COPY protocol protocol
COPY gcs gcs
COPY sitl_sim sitl_sim
RUN pip wheel --no-cache-dir --wheel-dir /wheels .

FROM python:3.11-slim
COPY --from=build /wheels /wheels
RUN pip install --no-cache-dir --no-index --find-links /wheels radswarm \
    && rm -rf /wheels

# The mount points of the data volume and of the Zenoh credentials volumes of
# docker/compose.yaml, owned by the user: an empty named volume takes this owner and mode
# when first mounted, so docker/credentials.sh can write into it without root.
RUN useradd --create-home --uid 10001 radswarm \
    && mkdir -p /var/lib/radswarm /etc/radswarm/ca /etc/radswarm/certs \
    && chown radswarm:radswarm /var/lib/radswarm /etc/radswarm/ca /etc/radswarm/certs \
    && chmod 700 /etc/radswarm/ca /etc/radswarm/certs
COPY docker/radswarm/warm_cache.py /usr/local/lib/radswarm/warm_cache.py
USER radswarm
WORKDIR /home/radswarm
# numba's compile cache: site-packages is not writable by this user. Filled here, once,
# so a container loads sitl-sim's and gcs serve's kernels instead of compiling them at every start.
ENV NUMBA_CACHE_DIR=/home/radswarm/.cache/numba \
    PYTHONUNBUFFERED=1
RUN python /usr/local/lib/radswarm/warm_cache.py

# MAVLink offboard links (gcs serve listens, one port per vehicle) and the GCS link.
EXPOSE 14540-14549/udp 14550/udp

CMD ["gcs", "--help"]
