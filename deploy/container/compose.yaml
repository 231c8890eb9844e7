# loopwatch on one host, in containers: a router, a daemon, the simulated plant and an alarm
# watcher, all on a private network (no access from outside, no published port).
#
#   docker compose -f deploy/container/compose.yaml up --build     (or: podman compose ...)
#   docker compose -f deploy/container/compose.yaml logs -f watch
#
# The daemon watches the three area-1 loops of ../registry.example.yaml, which the plant
# simulates (ten times faster than real time) with the paper's pole change on area1/dcmotor1 at
# t = 600 s; after commissioning (3000 samples, about 30 s here) the watcher prints the alarm.
# To let HMIs on other hosts in, drop `internal: true` and publish the router's port
# (ports: ["7447:7447"]).

name: loopwatch

x-image: &image
  image: loopwatch:latest
  build:
    context: ../..
    dockerfile: deploy/container/Containerfile

services:
  router:
    <<: *image
    # a single-router site; listening on every interface of the container, on the private network
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    networks: [plant]
    restart: on-failure
    stop_signal: SIGTERM
    stop_grace_period: 10s
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 2).close()"]
      interval: 5s
      timeout: 3s
      retries: 10
      start_period: 5s

  daemon:
    <<: *image
    command:
      - serve
      - --registry
      - /etc/loopwatch/registry.yaml
      - --state-dir
      - /var/lib/loopwatch
      - --zenoh-config
      - /etc/loopwatch/zenoh/daemon-client.json5
      - --connect
      - tcp/router:7447
    environment:
      LOOPWATCH_DAEMON_ID: area1-daemon
      LOOPWATCH_INGEST_WORKERS: "2"
    volumes:
      - state:/var/lib/loopwatch
      - ../registry.example.yaml:/etc/loopwatch/registry.yaml:ro
    networks: [plant]
    depends_on:
      router: {condition: service_healthy}
    restart: on-failure
    stop_signal: SIGTERM
    stop_grace_period: 10s

  plant:
    <<: *image
    entrypoint: ["loopwatch-plant"]
    command:
      - --zenoh-config
      - /etc/loopwatch/zenoh/publisher-client.json5
      - --connect
      - tcp/router:7447
      - --loops
      - area1/dcmotor1=dc_motor
      - --loops
      - area1/fic101=fopdt
      - --loops
      - area1/tic7=sopdt
      - --speed
      - "10"
      - --fault
      - area1/dcmotor1@600s:poles
    networks: [plant]
    depends_on:
      router: {condition: service_healthy}
    restart: on-failure

  watch:
    <<: *image
    entrypoint: ["loopwatch-watch"]
    command:
      - --zenoh-config
      - /etc/loopwatch/zenoh/hmi-client.json5
      - --connect
      - tcp/router:7447
      - --events
    networks: [plant]
    depends_on:
      router: {condition: service_healthy}
    restart: on-failure

  # the OPC UA bridge, instead of the simulated plant, where a DCS speaks OPC UA: not started
  # by default (docker compose --profile opcua up); it alone also reaches the DCS's network.
  # The password comes from the environment compose runs in; the certificates from the host's
  # /etc/loopwatch/opcua (bridge.example.yaml names them relative to /etc/loopwatch).
  opcua:
    <<: *image
    profiles: [opcua]
    entrypoint: ["loopwatch-opcua"]
    command:
      - --config
      - /etc/loopwatch/bridge.yaml
      - --zenoh-config
      - /etc/loopwatch/zenoh/publisher-client.json5
      - --connect
      - tcp/router:7447
    environment:
      LOOPWATCH_OPCUA_PASSWORD: ${LOOPWATCH_OPCUA_PASSWORD:-}
    volumes:
      - ../bridge.example.yaml:/etc/loopwatch/bridge.yaml:ro
      - /etc/loopwatch/opcua:/etc/loopwatch/opcua:ro
    networks: [plant, dcs]
    depends_on:
      router: {condition: service_healthy}
    restart: on-failure

volumes:
  state: {}

networks:
  plant:
    internal: true
  dcs: {}
