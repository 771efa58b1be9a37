# The distributed platoon as containers (docs/DISTRIBUTED.md "Across hosts" and "Security").
#
# First make the run's credentials (one user and password per role, 0600 files, the router's
# user dictionary, access control and complete zenohd configuration) in ./secrets:
#
#   python -m platoon.common.credentials --run compose --agents 25 --out secrets
#   # or with mutual TLS (a run CA and a certificate per role and for the router):
#   python -m platoon.common.credentials --run compose --agents 25 --out secrets --tls --host router
#   # and then PLATOON_ROUTER=tls/router:7447 for every service
#
# The --run and --agents given there must be the PLATOON_RUN and the scenario's UAV count below:
# the router refuses every client without the credentials, and every key outside a role's own.
#
#   docker-compose -f compose.yaml config     # validate (Debian's compose v1 needs no engine)
#   docker-compose up --build                 # everything on one host
#
# Across hosts, run the router, recorder, world and leader on one host and an agents service on
# each of the others, pointing PLATOON_ROUTER at the first host (its port 7447 is published), with
# a copy of ./secrets holding that host's agents' files (agent.<j>.json, supervisor.json and with
# TLS their .pem/.key and ca.pem):
#
#   host A:  docker-compose up router recorder world leader
#   host B:  PLATOON_ROUTER=tcp/hostA:7447 docker-compose up --no-deps agents-a
#   host C:  PLATOON_ROUTER=tcp/hostA:7447 docker-compose up --no-deps agents-b
#
# Every platoon service is the same image, built from this repository (Dockerfile). The world
# waits for all 25 agents' and the leader's liveliness tokens before tick 0, and starts only once
# the recorder is subscribed (its health check), so no tick goes unrecorded. The run folder is
# written to ./runs/<run> on the recorder's host when the world's end event arrives.
#
# Keep every service command a one-line JSON-style list: tests/test_compose.py reads them
# without a YAML library and checks each against its module's argument parser.

x-platoon: &platoon
  build: .
  image: platoon:local
  init: true
  restart: "no"
  volumes:
    - ./secrets:/secrets:ro
  environment:
    PYTHONUNBUFFERED: "1"
    OMP_NUM_THREADS: "1"
    OPENBLAS_NUM_THREADS: "1"

services:
  router:
    image: eclipse/zenoh:1.10.2
    init: true
    restart: unless-stopped
    command: ["-c", "/etc/zenoh/secrets/zenohd.json5"]
    volumes:
      - ./secrets:/etc/zenoh/secrets:ro
    ports:
      - "7447:7447/tcp"

  recorder:
    <<: *platoon
    command: ["python", "-m", "platoon.tools.recorder", "--scenario", "${PLATOON_SCENARIO:-paper}", "--run", "${PLATOON_RUN:-compose}", "--connect", "${PLATOON_ROUTER:-tcp/router:7447}", "--credentials", "/secrets/recorder.json", "--out", "/runs/${PLATOON_RUN:-compose}", "--serve-cache", "--ready-file", "/tmp/recorder.ready"]
    volumes:
      - ./runs:/runs
      - ./secrets:/secrets:ro
    depends_on:
      - router
    healthcheck:
      test: ["CMD", "test", "-f", "/tmp/recorder.ready"]
      interval: 1s
      timeout: 1s
      retries: 120

  world:
    <<: *platoon
    command: ["python", "-m", "platoon.world", "--scenario", "${PLATOON_SCENARIO:-paper}", "--run", "${PLATOON_RUN:-compose}", "--connect", "${PLATOON_ROUTER:-tcp/router:7447}", "--credentials", "/secrets/world.json", "--pace", "${PLATOON_PACE:-realtime}", "--start-timeout", "300"]
    depends_on:
      router:
        condition: service_started
      recorder:
        condition: service_healthy

  leader:
    <<: *platoon
    command: ["python", "-m", "platoon.leader", "--scenario", "${PLATOON_SCENARIO:-paper}", "--run", "${PLATOON_RUN:-compose}", "--connect", "${PLATOON_ROUTER:-tcp/router:7447}", "--credentials", "/secrets/leader.json", "--pace", "${PLATOON_PACE:-realtime}"]
    depends_on:
      - router

  agents-a:
    <<: *platoon
    command: ["platoon", "agents", "--ids", "1-12", "--scenario", "${PLATOON_SCENARIO:-paper}", "--run", "${PLATOON_RUN:-compose}", "--connect", "${PLATOON_ROUTER:-tcp/router:7447}", "--credentials", "/secrets"]
    depends_on:
      - router

  agents-b:
    <<: *platoon
    command: ["platoon", "agents", "--ids", "13-25", "--scenario", "${PLATOON_SCENARIO:-paper}", "--run", "${PLATOON_RUN:-compose}", "--connect", "${PLATOON_ROUTER:-tcp/router:7447}", "--credentials", "/secrets"]
    depends_on:
      - router
