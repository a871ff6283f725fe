# MAVLink 2 signing on every link of the rehearsal stack: layer this file on compose.yaml.
#
#   docker compose -f docker/compose.yaml -f docker/compose.signed.yaml up --build
#
# The key is read from docker/keys/fleet.key on the host (never in the image, never
# committed) and mounted read-only into each container. gcs serve reads it through
# compose-sim-signed.toml (key_file relative to the config); each sitl-sim through
# --signing-key. The Zenoh credentials are compose.yaml's (volume fleet-certs); these
# volumes lists add to compose.yaml's.
services:
  gcs:
    volumes:
      - ./compose-sim-signed.toml:/etc/radswarm/gcs.toml:ro
      - ./keys/fleet.key:/etc/radswarm/keys/fleet.key:ro

  sitl1:
    volumes:
      - ./keys/fleet.key:/run/secrets/fleet.key:ro
    command: ["sitl-sim", "--vehicles", "1", "--sysid", "1", "--host", "gcs", "--base-port", "14540",
              "--gcs-port", "14550", "--zenoh", "tls/zenohd:7447", "--zenoh-certs", "/etc/radswarm/certs",
              "--fleet", "default", "--scenario", "paper", "--source-intensity", "17000.0", "--background", "0.00583",
              "--cross-section", "2.77e-06", "--seed", "0",
              "--target-epoch", "${TARGET_EPOCH:?export TARGET_EPOCH (Unix seconds) for every vehicle}",
              "--signing-key", "/run/secrets/fleet.key"]

  sitl2:
    volumes:
      - ./keys/fleet.key:/run/secrets/fleet.key:ro
    command: ["sitl-sim", "--vehicles", "1", "--sysid", "2", "--host", "gcs", "--base-port", "14540",
              "--gcs-port", "14550", "--zenoh", "tls/zenohd:7447", "--zenoh-certs", "/etc/radswarm/certs",
              "--fleet", "default", "--scenario", "paper", "--source-intensity", "17000.0", "--background", "0.00583",
              "--cross-section", "2.77e-06", "--seed", "0",
              "--target-epoch", "${TARGET_EPOCH:?export TARGET_EPOCH (Unix seconds) for every vehicle}",
              "--signing-key", "/run/secrets/fleet.key"]

  sitl3:
    volumes:
      - ./keys/fleet.key:/run/secrets/fleet.key:ro
    command: ["sitl-sim", "--vehicles", "1", "--sysid", "3", "--host", "gcs", "--base-port", "14540",
              "--gcs-port", "14550", "--zenoh", "tls/zenohd:7447", "--zenoh-certs", "/etc/radswarm/certs",
              "--fleet", "default", "--scenario", "paper", "--source-intensity", "17000.0", "--background", "0.00583",
              "--cross-section", "2.77e-06", "--seed", "0",
              "--target-epoch", "${TARGET_EPOCH:?export TARGET_EPOCH (Unix seconds) for every vehicle}",
              "--signing-key", "/run/secrets/fleet.key"]
