# radswarm field stack, rehearsed on one host: a zenohd router, one sitl-sim per
# vehicle (so one can be stopped or killed to rehearse a vehicle loss) and gcs serve.
#
#   export TARGET_EPOCH=$(date +%s)          # every vehicle simulates the same target
#   docker compose -f docker/compose.yaml up --build
#
# Wiring (see README.md):
#   Zenoh   every node is a client of tcp/zenohd:7447; the router's port is published
#           on the host (7447/tcp) for dashboards and for routers on other hosts.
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
  zenohd:
    image: radswarm-zenohd:1.10.2
    build: zenohd
    init: true
    # Edit router.json5 (e.g. to link a router on another host) without rebuilding.
    volumes:
      - ./zenohd/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "7447:7447/tcp"
    restart: unless-stopped
    networks: [fleet]

  gcs:
    <<: *radswarm
    command: ["gcs", "serve", "--config", "/etc/radswarm/gcs.toml", "--out", "/var/lib/radswarm/tlogs"]
    volumes:
      - ./compose-sim.toml:/etc/radswarm/gcs.toml:ro
      - gcs-data:/var/lib/radswarm
    depends_on: [zenohd]

  # Vehicle K. The world, fleet and detector model are compose-sim.toml's; one seed and
  # one TARGET_EPOCH for all, so every vehicle simulates (and publishes) the same target.
  # sitl-sim resolves the gcs host name once at start, so the vehicles start after gcs.
  # No restart policy: a stopped vehicle stays lost until `docker compose start sitlK`.
  sitl1:
    <<: *radswarm
    command: ["sitl-sim", "--vehicles", "1", "--sysid", "1", "--host", "gcs", "--base-port", "14540",
              "--gcs-port", "14550", "--zenoh", "tcp/zenohd:7447", "--fleet", "default",
              "--scenario", "paper", "--source-intensity", "17000.0", "--background", "0.00583",
              "--cross-section", "2.77e-06", "--seed", "0",
              "--target-epoch", "${TARGET_EPOCH:?export TARGET_EPOCH (Unix seconds) for every vehicle}"]
    depends_on: [zenohd, gcs]

  sitl2:
    <<: *radswarm
    command: ["sitl-sim", "--vehicles", "1", "--sysid", "2", "--host", "gcs", "--base-port", "14540",
              "--gcs-port", "14550", "--zenoh", "tcp/zenohd:7447", "--fleet", "default",
              "--scenario", "paper", "--source-intensity", "17000.0", "--background", "0.00583",
              "--cross-section", "2.77e-06", "--seed", "0",
              "--target-epoch", "${TARGET_EPOCH:?export TARGET_EPOCH (Unix seconds) for every vehicle}"]
    depends_on: [zenohd, gcs]

  sitl3:
    <<: *radswarm
    command: ["sitl-sim", "--vehicles", "1", "--sysid", "3", "--host", "gcs", "--base-port", "14540",
              "--gcs-port", "14550", "--zenoh", "tcp/zenohd:7447", "--fleet", "default",
              "--scenario", "paper", "--source-intensity", "17000.0", "--background", "0.00583",
              "--cross-section", "2.77e-06", "--seed", "0",
              "--target-epoch", "${TARGET_EPOCH:?export TARGET_EPOCH (Unix seconds) for every vehicle}"]
    depends_on: [zenohd, gcs]

volumes:
  gcs-data:

networks:
  fleet:
