# The radswarm field router: the official zenohd image, run on the configuration
# `gcs router-config` makes from the deployment file (mutual TLS, and the access control
# of the deployment's fleet and team; see docker/README.md). No configuration is baked in:
# a router without the fleet's access control would let anyone publish counts.
#
#   docker build -t radswarm-zenohd docker/zenohd
#   docker run --init -p 7447:7447/tcp -v "$PWD/certs:/etc/radswarm/certs:ro" radswarm-zenohd
#
# The configuration names its TLS files by absolute path: mount the credentials directory at
# the path the deployment file resolved them to (above, /etc/radswarm/certs, the path of
# docker/compose.yaml), with router.json5 (gcs router-config ... > router.json5) in it.
#
# Pinned to the Zenoh release radswarm is tested against (the eclipse-zenoh Python
# package, 1.x); routers and clients of one fleet should run the same 1.x release.
ARG ZENOH_VERSION=1.10.2
FROM eclipse/zenoh:${ZENOH_VERSION}

# 7447 mutual TLS for the fleet; 7448 plain, read-only, if the configuration has it (--plain).
EXPOSE 7447/tcp 7448/tcp

# The image's entrypoint runs /zenohd with these arguments.
CMD ["-c", "/etc/radswarm/certs/router.json5"]
