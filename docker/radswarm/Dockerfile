# The radswarm image: the `gcs` and `sitl-sim` console scripts, nothing else.
#
# Build from the repository root (the context is the source tree):
#   docker build -f docker/radswarm/Dockerfile -t radswarm .
#
# BASE is any Debian-family image with python3 >= 3.11 and its venv module: the official
# python:3.11-slim in the field; where no registry is reachable, the bookworm base
# docker/rehearse.sh makes from Debian's packages (--build-arg BASE=localhost/bookworm-py:local).
# The project lives in a virtualenv, so both bases install it the same way (Debian's own
# python3 refuses a system-wide pip install, PEP 668).
#
# No key or site config is baked in: mount the deployment TOML, the MAVLink
# signing key and the Zenoh credentials at run time (see docker/README.md).

ARG BASE=python:3.11-slim

FROM ${BASE} AS build
# A compiler for any dependency without a wheel for this platform (e.g. arm64 boards).
# Empty (--build-arg BUILD_PACKAGES=) where every dependency has a wheel, as on amd64: the
# compilers are the slowest step of a build from a clean store.
ARG BUILD_PACKAGES=build-essential
RUN if [ -n "$BUILD_PACKAGES" ]; then \
        apt-get update \
        && apt-get install -y --no-install-recommends $BUILD_PACKAGES \
        && rm -rf /var/lib/apt/lists/*; \
    fi
RUN python3 -m venv /opt/radswarm
WORKDIR /src
# The dependencies first, from pyproject.toml alone: a change of the sources (or of the
# README, the package's description) rebuilds only the project's own wheel, not the layer of
# every dependency.
COPY pyproject.toml ./
RUN /opt/radswarm/bin/python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" > /requirements.txt \
    && /opt/radswarm/bin/pip wheel --no-cache-dir --wheel-dir /wheels/deps -r /requirements.txt
COPY README.md ./
COPY protocol protocol
COPY gcs gcs
COPY sitl_sim sitl_sim
COPY radswarm_tools radswarm_tools
RUN /opt/radswarm/bin/pip wheel --no-cache-dir --no-deps --wheel-dir /wheels/project .

FROM ${BASE}
# Dependencies and project in two layers, for the same reason as above.
COPY --from=build /requirements.txt /wheels/deps /wheels/deps/
RUN python3 -m venv /opt/radswarm \
    && /opt/radswarm/bin/pip install --no-cache-dir --no-index --find-links /wheels/deps \
        -r /wheels/deps/requirements.txt \
    && rm -rf /wheels
COPY --from=build /wheels/project /wheels/project
RUN /opt/radswarm/bin/pip install --no-cache-dir --no-index --no-deps /wheels/project/*.whl \
    && rm -rf /wheels
ENV PATH=/opt/radswarm/bin:$PATH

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
