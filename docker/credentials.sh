#!/bin/sh
# The rehearsal stack's Zenoh credentials and router configuration (docker/compose.yaml,
# service `credentials`, a one-shot run before every other service).
#
#   1. the fleet CA in $CA_DIR (volume fleet-ca, mounted in this service only: ca.key never
#      reaches the router, the ground station or the vehicles);
#   2. one certificate per node of the deployment, issued there: gcs, tracker, vehicle-K for
#      every [[vehicles]] sysid of compose-sim.toml, and the router with the compose host name
#      zenohd (every client verifies the router's name);
#   3. ca.pem and the node files copied into $CERTS_DIR (volume fleet-certs, read-only in every
#      other service; sitl-sim --zenoh-certs and the [zenoh] table of gcs.toml read them there);
#   4. the router's configuration, access control from the deployment's fleet and team
#      (gcs router-config), written to $CERTS_DIR/router.json5 for zenohd -c.
#
# Idempotent: the CA and a certificate are made only if missing, so `docker compose up` again,
# or a restart, keeps the fleet's identities; step 4 is redone every time, so the router follows
# the deployment file. A new CA (its volume deleted) reissues every certificate.
set -eu

CONFIG="${RADSWARM_CONFIG:-/etc/radswarm/gcs.toml}"
CA_DIR="${RADSWARM_CA_DIR:-/etc/radswarm/ca}"
CERTS_DIR="${RADSWARM_CERTS_DIR:-/etc/radswarm/certs}"
FLEET="default"
# The team of compose-sim.toml (fleet "default", sysids 1..3) and the nodes every deployment has.
NODES="gcs tracker vehicle-1 vehicle-2 vehicle-3"

for dir in "$CA_DIR" "$CERTS_DIR"; do
    if [ ! -w "$dir" ]; then
        echo "credentials: $dir is not writable by uid $(id -u); rebuild the radswarm image" \
             "(it creates the directory for its user) or delete the volume" >&2
        exit 1
    fi
done

# --force replaces what is left of a half-made CA or certificate (a file without its pair).
new_ca=no
if [ ! -f "$CA_DIR/ca.pem" ] || [ ! -f "$CA_DIR/ca.key" ]; then
    gcs certs init "$CA_DIR" --fleet "$FLEET" --force
    new_ca=yes    # certificates of an earlier CA are no longer trusted: reissue them all
fi
for node in $NODES router; do
    if [ "$new_ca" = yes ] || [ ! -f "$CA_DIR/$node.pem" ] || [ ! -f "$CA_DIR/$node.key" ]; then
        if [ "$node" = router ]; then
            gcs certs issue "$CA_DIR" router --host zenohd --force
        else
            gcs certs issue "$CA_DIR" "$node" --force
        fi
    fi
done

# Everything but the CA's key; cp -p keeps the keys 0600.
cp -p "$CA_DIR/ca.pem" "$CERTS_DIR/"
for node in $NODES router; do
    cp -p "$CA_DIR/$node.pem" "$CA_DIR/$node.key" "$CERTS_DIR/"
done

# 7447 mutual TLS for the fleet; 7448 plain and read-only, for dashboards on the host (the
# compose network reaches the router on eth0). Written beside, then renamed: a failure never
# leaves zenohd half a configuration.
gcs router-config "$CONFIG" --listen tls/0.0.0.0:7447 --plain tcp/0.0.0.0:7448 --plain-interface eth0 \
    > "$CERTS_DIR/router.json5.new"
mv "$CERTS_DIR/router.json5.new" "$CERTS_DIR/router.json5"
echo "credentials: fleet $FLEET, nodes $NODES router; router configuration $CERTS_DIR/router.json5"
