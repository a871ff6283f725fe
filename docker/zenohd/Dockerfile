# The radswarm field router: the official zenohd image with our router config.
#
#   docker build -t radswarm-zenohd docker/zenohd
#   docker run --init -p 7447:7447/tcp radswarm-zenohd
#
# Pinned to the Zenoh release radswarm is tested against (the eclipse-zenoh Python
# package, 1.x); routers and clients of one fleet should run the same 1.x release.
ARG ZENOH_VERSION=1.10.2
FROM eclipse/zenoh:${ZENOH_VERSION}

COPY router.json5 /etc/zenoh/router.json5

EXPOSE 7447/tcp

# The image's entrypoint runs /zenohd with these arguments.
CMD ["-c", "/etc/zenoh/router.json5"]
