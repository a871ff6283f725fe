# radswarm field stack, rehearsed on one host: a zenohd router, one sitl-sim per
# vehicle (so one can be stopped or killed to rehearse a vehicle loss) and gcs serve.
#
#   export TARGET_EPOCH=$(date +%s)          # every vehicle simulates the same target
#   docker compose -f docker/compose.yaml up --build
#
# Wiring (see README.md):
#   Zenoh   every node is a client of tls/zenohd:7447 (mutual TLS, each with its own
#           certificate); the router grants each node its keys (access control made from
#           compose-sim.toml by `gcs router-config`). The one-shot service `credentials`
#           (credentials.sh) makes the certificates and that router configuration first.
#           Published on the host: 7447/tcp (TLS) and 7448/tcp (plain, read-only, for
#           dashboards).
#   MAVLink sitlK sends its offboard link to gcs:14539+K (UDP), where gcs serve listens
#           (docker/compose-sim.toml); the MAVLink ports stay on the private network.
name: radswarm

x-radswarm: &radswarm
  image: radswarm:latest
  build:
    context: ..
    dockerfile: docker/radswarm/Dockerfile
  init: true
  # SIGINT is the clean stop of both console scripts (links and Zenoh session closed).
  stop_signal: SIGINT
  stop_grace_period: 10s
  networks: [fleet]

services:
  # One shot, before everything else: the fleet CA (volume fleet-ca, this service only), one
  # certificate per node and the router's configuration (volume fleet-certs). Made only if
  # missing, so the fleet keeps its identities across restarts; the router configuration is
  # regenerated from compose-sim.toml every time.
  credentials:
    <<: *radswarm
    command: ["sh", "/usr/local/lib/radswarm/credentials.sh"]
    volumes:
      - ./credentials.sh:/usr/local/lib/radswarm/credentials.sh:ro
      - ./compose-sim.toml:/etc/radswarm/gcs.toml:ro
      - fleet-ca:/etc/radswarm/ca
      - fleet-certs:/etc/radswarm/certs

  zenohd:
    image: radswarm-zenohd:1.10.2
    build: zenohd
    init: true
    # The generated configuration names its TLS files by absolute path under
    # /etc/radswarm/certs: the volume is mounted at the same path here.
    command: ["-c", "/etc/radswarm/certs/router.json5"]
    volumes:
      - fleet-certs:/etc/radswarm/certs:ro
    # 7447 mutual TLS, for the fleet (nodes on other hosts too); 7448 plain and read-only
    # (--plain-interface eth0 in credentials.sh), for dashboards on this host only.
    ports:
      - "7447:7447/tcp"
      - "127.0.0.1:7448:7448/tcp"
    restart: unless-stopped
    networks: [fleet]
    depends_on:
      credentials:
        condition: service_completed_successfully

  gcs:
    <<: *radswarm
    command: ["gcs", "serve", "--config", "/etc/radswarm/gcs.toml", "--out", "/var/lib/radswarm/tlogs"]
    volumes:
      - ./compose-sim.toml:/etc/radswarm/gcs.toml:ro
      - fleet-certs:/etc/radswarm/certs:ro
      - gcs-data:/var/lib/radswarm
    depends_on:
      credentials:
        condition: service_completed_successfully
      zenohd:
        condition: service_started

  # Vehicle K. The world, fleet and detector model are compose-sim.toml's; one seed and
  # one TARGET_EPOCH for all, so every vehicle simulates (and publishes) the same target.
  # sitl-sim resolves the gcs host name once at start, so the vehicles start after gcs.
  # No restart policy: a stopped vehicle stays lost until `docker compose start sitlK`.
  sitl1:
    <<: *radswarm
    command: ["sitl-sim", "--vehicles", "1", "--sysid", "1", "--host", "gcs", "--base-port", "14540",
              "--gcs-port", "14550", "--zenoh", "tls/zenohd:7447", "--zenoh-certs", "/etc/radswarm/certs",
              "--fleet", "default", "--scenario", "paper", "--source-intensity", "17000.0", "--background", "0.00583",
              "--cross-section", "2.77e-06", "--seed", "0",
              "--target-epoch", "${TARGET_EPOCH:?export TARGET_EPOCH (Unix seconds) for every vehicle}"]
    volumes:
      - fleet-certs:/etc/radswarm/certs:ro
    depends_on:
      credentials:
        condition: service_completed_successfully
      zenohd:
        condition: service_started
      gcs:
        condition: service_started

  sitl2:
    <<: *radswarm
    command: ["sitl-sim", "--vehicles", "1", "--sysid", "2", "--host", "gcs", "--base-port", "14540",
              "--gcs-port", "14550", "--zenoh", "tls/zenohd:7447", "--zenoh-certs", "/etc/radswarm/certs",
              "--fleet", "default", "--scenario", "paper", "--source-intensity", "17000.0", "--background", "0.00583",
              "--cross-section", "2.77e-06", "--seed", "0",
              "--target-epoch", "${TARGET_EPOCH:?export TARGET_EPOCH (Unix seconds) for every vehicle}"]
    volumes:
      - fleet-certs:/etc/radswarm/certs:ro
    depends_on:
      credentials:
        condition: service_completed_successfully
      zenohd:
        condition: service_started
      gcs:
        condition: service_started

  sitl3:
    <<: *radswarm
    command: ["sitl-sim", "--vehicles", "1", "--sysid", "3", "--host", "gcs", "--base-port", "14540",
              "--gcs-port", "14550", "--zenoh", "tls/zenohd:7447", "--zenoh-certs", "/etc/radswarm/certs",
              "--fleet", "default", "--scenario", "paper", "--source-intensity", "17000.0", "--background", "0.00583",
              "--cross-section", "2.77e-06", "--seed", "0",
              "--target-epoch", "${TARGET_EPOCH:?export TARGET_EPOCH (Unix seconds) for every vehicle}"]
    volumes:
      - fleet-certs:/etc/radswarm/certs:ro
    depends_on:
      credentials:
        condition: service_completed_successfully
      zenohd:
        condition: service_started
      gcs:
        condition: service_started

volumes:
  fleet-ca:
  fleet-certs:
  gcs-data:

networks:
  fleet:
